# The article's three drones in their 4 m triangle climbing 50 m while turning 90 degrees
# right: the climb starts 400 m before the corner and ends 400 m after it (a 3.2 % path,
# about 1.1 m/s), so the whole turn is flown mid-climb. Local metres about home.
name: climb_turn
description: >-
  Article start, 4 m triangle slots; north 1.2 km level, a 50 m climb spread over 800 m
  about a right 90-degree corner, then east level; tuned inner loops; 200 s.
duration_s: 200
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
vehicle: {gains: tuned}
guidance: slots
drones:
  - {id: 1, role: leader, start: {x_m: 0.0, y_m: 0.0, alt_m: 300.0}, heading_deg: 0.0}
  - {id: 2, role: follower, start: {x_m: -1.9, y_m: 0.7, alt_m: 298.0}, heading_deg: 0.0}
  - {id: 3, role: follower, start: {x_m: -1.9, y_m: -1.3, alt_m: 298.0}, heading_deg: 0.0}
route:
  - {x_m: 0.0, y_m: 0.0, alt_m: 300.0}
  - {x_m: 1200.0, y_m: 0.0, alt_m: 300.0}    # climb starts
  - {x_m: 1600.0, y_m: 0.0, alt_m: 325.0}    # the corner, mid-climb
  - {x_m: 1600.0, y_m: 400.0, alt_m: 350.0}  # climb ends
  - {x_m: 1600.0, y_m: 3000.0, alt_m: 350.0}
mission: {end: hold}
apf: {r_min_m: 2.0, r_max_m: 10.0, desired_distance_m: 4.0, b: 1.0, c: 1.0}
topology: {edges: null}
formation:
  slots:
    1: {x_m: 0.0, y_m: 0.0, alt_m: 0.0}
    2: {x_m: -3.4641, y_m: 2.0, alt_m: 0.0}
    3: {x_m: -3.4641, y_m: -2.0, alt_m: 0.0}
