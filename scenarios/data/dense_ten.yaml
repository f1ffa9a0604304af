# Ten drones packed 2-3 m apart (two pairs start below r_min = 2 m) that must open out
# into a 2 x 5 grid with 4 m spacing, then fly north in it. Generated once from a seeded
# random draw; the numbers are fixed here. Local metres about home: x north, y east, alt up.
name: dense_ten
description: >-
  10 drones started 1.8-2.7 m from their nearest neighbour (2 pairs
  below r_min) expand to a 2 x 5 grid of 4 m slots while flying north at 18 m/s; 120 s.
duration_s: 120
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
# The article\'s guidance: followers fly the weighted mean of their neighbours\' velocities
# (kept so the straight-line figures in the README stay reproducible; see paper_turns for slots).
guidance: consensus
drones:  # the 4 m grid shrunk to 2.5 m, plus up to 0.45 m (horizontal) and 0.3 m (vertical) of noise
  - {id: 1, role: leader, start: {x_m: 0.1, y_m: -0.2, alt_m: 299.7}}
  - {id: 2, role: follower, start: {x_m: -0.4, y_m: -5.4, alt_m: 299.8}}
  - {id: 3, role: follower, start: {x_m: 0.3, y_m: -2.1, alt_m: 300.1}}
  - {id: 4, role: follower, start: {x_m: 0.1, y_m: 2.7, alt_m: 300.1}}
  - {id: 5, role: follower, start: {x_m: 0.0, y_m: 5.4, alt_m: 300.1}}
  - {id: 6, role: follower, start: {x_m: -2.2, y_m: -5.4, alt_m: 299.9}}
  - {id: 7, role: follower, start: {x_m: -2.2, y_m: -2.9, alt_m: 300.3}}
  - {id: 8, role: follower, start: {x_m: -2.3, y_m: -0.3, alt_m: 300.3}}
  - {id: 9, role: follower, start: {x_m: -2.2, y_m: 2.5, alt_m: 300.1}}
  - {id: 10, role: follower, start: {x_m: -2.7, y_m: 4.9, alt_m: 300.1}}
route:  # due north, so the grid's rows lie across the track; 3 km > 18 m/s x 120 s
  - {x_m: 0.1, y_m: -0.2, alt_m: 299.7}
  - {x_m: 3000.1, y_m: -0.2, alt_m: 299.7}
apf: {r_min_m: 2.0, r_max_m: 10.0, desired_distance_m: 4.0, b: 1.0, c: 1.0}
topology: {edges: null}  # complete digraph: 90 edges
formation:
  # Offsets from the leader's slot (front row centre); x north, y east. A pair's desired
  # distance is its slot distance (4, 5.7, 8 or 8.9 m); pairs farther than r_max are free.
  slots:
    1: {x_m: 0.0, y_m: 0.0, alt_m: 0.0}
    2: {x_m: 0.0, y_m: -8.0, alt_m: 0.0}
    3: {x_m: 0.0, y_m: -4.0, alt_m: 0.0}
    4: {x_m: 0.0, y_m: 4.0, alt_m: 0.0}
    5: {x_m: 0.0, y_m: 8.0, alt_m: 0.0}
    6: {x_m: -4.0, y_m: -8.0, alt_m: 0.0}
    7: {x_m: -4.0, y_m: -4.0, alt_m: 0.0}
    8: {x_m: -4.0, y_m: 0.0, alt_m: 0.0}
    9: {x_m: -4.0, y_m: 4.0, alt_m: 0.0}
    10: {x_m: -4.0, y_m: 8.0, alt_m: 0.0}
