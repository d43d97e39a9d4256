name: stall
description: Converter stall, output dynos held at 0, full pedal in D
profile:
  pedal: [[0, 0], [1, 0], [1.5, 1.0], [6, 1.0]]
  selector: [[0, "D"]]
output_hold: [[0, 0.0]]
duration_s: 6
recording: {rate_hz: 400}
