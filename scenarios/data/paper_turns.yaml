# The article's three drones (same start, same Table 1 field) flown through manoeuvres: a
# right 90-degree turn, a left 90-degree turn and a 180-degree reversal, with at least 60 s
# of straight flight between them. Slots make the article's spacing a shape: a 4 m
# equilateral triangle (every pair 4 m), the leader at its apex. Local metres about home.
name: paper_turns
description: >-
  Article start and field; slots of a 4 m equilateral triangle; route NE 1.5 km, right turn
  SE 1.4 km, left turn NE 1.4 km, reversal SW; tuned inner loops; 400 s.
duration_s: 400
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
vehicle: {gains: tuned}  # Table 2's heading loop settles in 38 s: too slow to turn together
guidance: slots
drones:
  - {id: 1, role: leader, start: {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}}
  - {id: 2, role: follower, start: {x_m: 1035.6, y_m: 4262.9, alt_m: 497.0}}
  - {id: 3, role: follower, start: {x_m: 1037.0, y_m: 4261.5, alt_m: 497.0}}
route:  # each leg >= 1.4 km: >= 78 s straight at 18 m/s between manoeuvres
  - {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}
  - {x_m: 2098.2, y_m: 5324.1, alt_m: 499.0}   # right 90 deg: NE -> SE
  - {x_m: 1108.2, y_m: 6314.0, alt_m: 499.0}   # left 90 deg: SE -> NE
  - {x_m: 2098.2, y_m: 7304.0, alt_m: 499.0}   # reversal: NE -> SW
  - {x_m: -376.7, y_m: 4829.1, alt_m: 499.0}
mission: {end: hold}
apf: {r_min_m: 2.0, r_max_m: 10.0, desired_distance_m: 4.0, b: 1.0, c: 1.0}
topology:
  edges: [[1, 2], [1, 3], [2, 1], [2, 3], [3, 1], [3, 2]]
formation:
  # x along the leader's track, y to its right: the followers 3.46 m behind, 2 m either side,
  # each on the side it starts on (drone 2 starts 1 m right of the leader's track, 3 left).
  slots:
    1: {x_m: 0.0, y_m: 0.0, alt_m: 0.0}
    2: {x_m: -3.4641, y_m: 2.0, alt_m: 0.0}
    3: {x_m: -3.4641, y_m: -2.0, alt_m: 0.0}
