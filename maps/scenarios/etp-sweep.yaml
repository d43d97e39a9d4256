name: etp-sweep
description: Torque-pulse sweep over speed and pedal; output dynos hold the speed in 3rd gear, lock-up closed
profile:
  pedal: [[0, 0.3], [4, 0.3], [4.5, 1.0], [6, 1.0], [6.5, 0.5], [8, 0.5], [8.5, 0.3], [24, 0.3]]
  selector: [[0, "D"]]
output_hold: [[0, 37.0], [8, 37.0], [20, 111.0], [24, 111.0]]
events:
  - {t_s: 0, force_gear: 3}
initial: {speed_kmh: 42.6, gear: 3}
duration_s: 24
recording: {rate_hz: 4000}
