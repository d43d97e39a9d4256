name: shift-quality
description: Tip-in launch with power-on upshifts, tip-out (coast), tip-in again (kickdown)
profile:
  pedal: [[0, 0], [1, 0], [1.2, 0.5], [18, 0.5], [18.2, 0], [24, 0], [24.2, 0.9], [32, 0.9]]
  brake: [[0, 0.3], [1.0, 0.3], [1.1, 0]]
  selector: [[0, "D"]]
duration_s: 32
recording: {rate_hz: 1000, archive_hz: {output_dyno: 1000, transmission: 1000, engine: 1000, wheels: 500}}
