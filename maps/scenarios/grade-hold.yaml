name: grade-hold
description: Car braked on a 20 % grade in neutral; must hold without creeping
profile:
  brake: [[0, 0.5]]
  selector: [[0, "N"]]
schedules:
  grade_pct: [[0, 20]]
duration_s: 10
recording: {rate_hz: 400}
