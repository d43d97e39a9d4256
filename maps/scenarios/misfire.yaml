name: misfire
description: Steady 2000 rpm in 3rd gear, part load, cylinder 3 misfires from 2 s to 5 s
profile:
  pedal: [[0, 0.5], [7, 0.5]]
  selector: [[0, "D"]]
output_hold: [[0, 46.4], [7, 46.4]]
events:
  - {t_s: 0, force_gear: 3}
  - {t_s: 2, misfire: 3}
  - {t_s: 5, misfire: 0}
initial: {speed_kmh: 53.5, gear: 3}
duration_s: 7
recording: {rate_hz: 4000}
