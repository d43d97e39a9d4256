name: wheel-spin
description: Full-pedal launch on ice with incline changes; the front wheels spin (paper Fig. 7)
profile:
  pedal: [[0, 0], [1.0, 0], [1.3, 1.0], [12, 1.0], [12.3, 0]]
  brake: [[0, 0.3], [1.0, 0.3], [1.1, 0]]
  selector: [[0, "D"]]
schedules:
  basis: time
  mu_left: [[0, 0.05]]
  mu_right: [[0, 0.05]]
  grade_pct: [[0, 0], [5, 0], [6, 6], [9, 6], [10, -4], [14, -4]]
duration_s: 14
recording: {rate_hz: 400}
