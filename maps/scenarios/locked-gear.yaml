name: locked-gear
description: Output dynos at constant speed, 4th gear held, lock-up closed; engine speed follows the ratio
profile:
  pedal: [[0, 0.3], [6, 0.3]]
  selector: [[0, "D"]]
output_hold: [[0, 60.0]]
events:
  - {t_s: 0, force_gear: 4}
initial: {speed_kmh: 69.1, gear: 4}
duration_s: 6
recording: {rate_hz: 400}
