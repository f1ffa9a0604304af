# A moving obstacle (another aircraft, a bird) flying head-on at the formation: the case the
# article's velocity term k(V_o) exists for. Local metres about home: x north, y east, alt up.
name: intruder
description: >-
  Paper formation and route; a sphere of radius 3 m starts 1500 m ahead, 4 m right of the
  route, flying the reverse course at 25 m/s: closing at 43 m/s, it meets the formation
  after about 35 s; 90 s.
duration_s: 90
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
# The article\'s guidance: followers fly the weighted mean of their neighbours\' velocities
# (kept so the straight-line figures in the README stay reproducible; see paper_turns for slots).
guidance: consensus
drones:
  - {id: 1, role: leader, start: {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}}
  - {id: 2, role: follower, start: {x_m: 1035.6, y_m: 4262.9, alt_m: 497.0}}
  - {id: 3, role: follower, start: {x_m: 1037.0, y_m: 4261.5, alt_m: 497.0}}
route:
  - {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}
  - {x_m: 7755.0, y_m: 10980.9, alt_m: 499.0}
apf: {r_min_m: 2.0, r_max_m: 10.0, desired_distance_m: 4.0, b: 1.0, c: 1.0}
# The paper_obstacle field (see there for the sizing). k_factor_max = 20 > e^-1 x 43 m/s:
# the factor is not saturated at this closing speed, so it is 16.8 here against 7.6 for a
# static sphere; with c_o = 20 m that moves the reaction ~16 m farther out than for a static
# obstacle and ~50 m farther than without the velocity term (c_o ln(1 + k) in the tail).
obstacle_field: {r_min_m: 3.0, r_max_m: 100.0, b: 120.0, c: 20.0, k_factor_max: 20.0}
obstacles:
  - id: intruder-1
    # A + 1500 m along the route + 4 m to its right (heading 135 deg), mid-formation altitude.
    # Its surface passes 1 m from the route line: the formation must move to miss it.
    center: {x_m: 2095.33, y_m: 5326.89, alt_m: 498.0}
    radius_m: 3.0
    velocity: {north_mps: -17.678, east_mps: -17.678, up_mps: 0.0}  # 25 m/s at heading 225 deg
