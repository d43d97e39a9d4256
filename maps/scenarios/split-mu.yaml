name: split-mu
description: Launch with the left wheel on ice and the right on dry asphalt; the open differential limits both
profile:
  pedal: [[0, 0], [1.0, 0], [1.3, 0.7], [8, 0.7]]
  brake: [[0, 0.3], [1.0, 0.3], [1.1, 0]]
  selector: [[0, "D"]]
schedules:
  mu_left: [[0, 0.08]]
  mu_right: [[0, 1.0]]
duration_s: 8
recording: {rate_hz: 400, archive_hz: {wheels: 1000, output_dyno: 1000}}
