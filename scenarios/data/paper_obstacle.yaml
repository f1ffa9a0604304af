# The article's obstacle case: the paper formation meets a static spherical obstacle sitting
# on the planned path. Local metres about home: x north, y east, alt up.
name: paper_obstacle
description: >-
  Paper formation and route; a static sphere of radius 6 m centred on the route 600 m
  ahead of the leader's start (reached after about 33 s at 18 m/s); 120 s. The formation
  splits round it and closes up again slowly (the article's weak k_ij).
duration_s: 120
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
# The article\'s guidance: followers fly the weighted mean of their neighbours\' velocities
# (kept so the straight-line figures in the README stay reproducible; see paper_turns for slots).
guidance: consensus
drones:  # the article's start; weights default to leader 2, followers 1
  - {id: 1, role: leader, start: {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}}
  - {id: 2, role: follower, start: {x_m: 1035.6, y_m: 4262.9, alt_m: 497.0}}
  - {id: 3, role: follower, start: {x_m: 1037.0, y_m: 4261.5, alt_m: 497.0}}
route:  # A -> B at heading 45 deg, as in paper_three_drones
  - {x_m: 1037.5, y_m: 4263.4, alt_m: 499.0}
  - {x_m: 7755.0, y_m: 10980.9, alt_m: 499.0}
apf: {r_min_m: 2.0, r_max_m: 10.0, desired_distance_m: 4.0, b: 1.0, c: 1.0}
# Obstacle distances are to the sphere's surface. The article gives no b_o, c_o; these are
# sized for a fixed-wing that cannot brake (turn radius ~39 m at 18 m/s and 40 deg bank):
# c_o = 20 m so the field is felt ~75 m out (about 4 s ahead); b_o = 120 so the amplified
# field [1 + k(V_o)] g_o reaches the cruise speed (its saturation) ~30 m out at 18 m/s
# closing (k = 6.6), which turns the drones away; r_min_o = 3 m (twice the span) is the
# margin inside which the repulsion is at its maximum; k_factor_max = 20 keeps k(V_o)
# unsaturated up to 54 m/s closing. With the old field (b 5, c 3, 30 m) the repulsion only
# grew within ~3 m of the surface and the formation flew through the sphere.
obstacle_field: {r_min_m: 3.0, r_max_m: 100.0, b: 120.0, c: 20.0, k_factor_max: 20.0}
topology: {edges: null}  # complete digraph, as in the article
obstacles:
  - id: sphere-1
    # A + 600 m along the route (cos 45 deg = 0.7071), at the leader's altitude: dead ahead.
    center: {x_m: 1461.76, y_m: 4687.66, alt_m: 499.0}
    radius_m: 6.0
