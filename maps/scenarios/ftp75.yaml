name: ftp75
description: EPA FTP-75 (1874 s) with the driver model and engine torque pulses (paper Fig. 6)
cycle: ftp75
recording: {rate_hz: 100}
