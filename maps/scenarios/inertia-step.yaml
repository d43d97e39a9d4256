name: inertia-step
description: Torque step in neutral; with inertia compensation the input speed rises as an engine of J_e would
profile:
  pedal: [[0, 0], [1.0, 0], [1.0001, 0.4], [3, 0.4]]
  selector: [[0, "N"]]
events:
  - {t_s: 0, torque_pulse: false}
duration_s: 2.2
recording: {rate_hz: 4000}
