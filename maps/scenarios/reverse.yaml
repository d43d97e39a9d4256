name: reverse
description: Reverse launch, a stop, then a forward launch through v = 0 and a second stop
profile:
  selector: [[0, "N"], [0.5, "R"], [9, "D"]]
  pedal: [[0, 0], [1.5, 0], [1.8, 0.35], [5, 0.35], [5.2, 0], [10, 0], [10.3, 0.3], [14, 0.3], [14.2, 0]]
  brake: [[0, 0.3], [1.4, 0.3], [1.6, 0], [5.3, 0], [6.0, 0.5], [9.8, 0.5], [10.0, 0], [14.3, 0], [15, 0.5], [20, 0.5]]
duration_s: 20
recording: {rate_hz: 400}
