# The article's simulation (seed/improved-apf-formation.txt): three identical fixed-wing
# drones fly from A to B in formation, started close enough (1.98 m between drones 2 and 3,
# below r_min = 2 m) to trigger immediate avoidance. Positions are local metres about home:
# x north, y east, alt up.
name: paper_three_drones
description: >-
  Article start: three drones 2.80, 2.80 and 1.98 m apart, leader weight 2, Table 1
  parameters, route A -> B north-east at 18 m/s for 500 s, no obstacles.
duration_s: 500
seed: 0
# The article gives no geodetic origin; any plausible one works (the field is local).
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
# The article\'s guidance: followers fly the weighted mean of their neighbours\' velocities
# (kept so the straight-line figures in the README stay reproducible; see paper_turns for slots).
guidance: consensus
drones:
  # weight = the a_ij every neighbour applies to this drone (Table 1: leader 2, follower 1),
  # written out although they are the defaults.
  - {id: 1, role: leader, start: {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}, weight: 2.0}
  - {id: 2, role: follower, start: {x_m: 1035.6, y_m: 4262.9, alt_m: 497.0}, weight: 1.0}
  - {id: 3, role: follower, start: {x_m: 1037.0, y_m: 4261.5, alt_m: 497.0}, weight: 1.0}
# A is the leader's start; B is 9.5 km away at heading 45 deg, farther than the
# 18 m/s x 500 s = 9 km the formation covers, so the leader never reaches the end of the route.
route:
  - {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}
  - {x_m: 7755.0, y_m: 10980.9, alt_m: 499.0}
apf:  # Table 1
  r_min_m: 2.0
  r_max_m: 10.0
  desired_distance_m: 4.0
  b: 1.0
  c: 1.0
  k_ij: null                     # from the balance condition: 0.0061 for 4 m, as in Table 1
  max_separation_speed_mps: 5.0  # not in the article: the field's bound below r_min
  max_correction_mps: 6.0
obstacle_field: {r_min_m: 1.0, r_max_m: 30.0, b: 5.0, c: 3.0, k_factor_max: 5.0}
topology:
  # Directed complete digraph, i hears j for all i != j. Symmetric links, asymmetric
  # weights: 2 and 3 weigh the leader 2, the leader weighs them 1, so the followers yield.
  edges: [[1, 2], [1, 3], [2, 1], [2, 3], [3, 1], [3, 2]]
  edge_weights: null
formation:
  slots: null  # the article fixes only the 4 m spacing, not a shape: every pair wants 4 m
obstacles: []
radio: {loss: 0.0, latency_ms: 0.0, neighbour_timeout_s: 1.0}
wind: {north_mps: 0.0, east_mps: 0.0, up_mps: 0.0}
