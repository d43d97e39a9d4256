name: coastdown
description: Coastdown from 100 km/h in neutral on a level road (checks the road load A + Bv + Cv^2)
profile:
  selector: [[0, "N"]]
initial: {speed_kmh: 100, gear: 0}
duration_s: 60
