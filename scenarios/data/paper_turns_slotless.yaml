# paper_turns without slots: the article's formation as it is (every pair wants 4 m, no shape
# given). The followers fly consensus until the field has converged, then freeze the shape
# they reached as slots in the leader's frame and keep it through the same manoeuvres.
name: paper_turns_slotless
description: >-
  paper_turns with the article's slotless formation (every pair 4 m): the converged shape is
  frozen as slots; same route, tuned inner loops; 400 s.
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
  slots: null  # the article fixes only the 4 m spacing, not a shape
