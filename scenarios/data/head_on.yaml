# Two drones flying straight at each other, both hearing each other: the encounter that
# peer-avoidance methods (ORCA, a CBF filter) are built for. Local metres about home: x north,
# y east, alt up.
#
# Guidance flies formations, so the reverse course needs a pacer: drone 2 follows drone 3
# (weight 1000 in its consensus), which starts 1600 m farther north on the same line flying
# south and hears nobody, so it holds its course. Drone 3 meets drone 1 only after the
# flight ends (closing from 2000 m at 36 m/s: 55 s).
name: head_on
description: >-
  Drones 1 (leader, northbound) and 2 (southbound, paced by drone 3 far ahead of it) start
  400 m apart, 0.5 m offset, and hear each other: head-on at about 40 m/s closing; 30 s.
duration_s: 30
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
guidance: consensus
drones:
  - {id: 1, role: leader, start: {x_m: 0.0, y_m: 0.0, alt_m: 300.0}}
  - {id: 2, role: follower, start: {x_m: 400.0, y_m: 0.5, alt_m: 300.0}, heading_deg: 180.0}
  - {id: 3, role: follower, start: {x_m: 2000.0, y_m: 0.5, alt_m: 300.0}, heading_deg: 180.0,
     weight: 1000.0}
route:
  - {x_m: 0.0, y_m: 0.0, alt_m: 300.0}
  - {x_m: 5000.0, y_m: 0.0, alt_m: 300.0}
topology:
  # 1 and 2 hear each other; 2 hears its pacer 3; 3 hears nobody.
  edges: [[1, 2], [2, 1], [2, 3]]
