# dense_ten's formation (10 drones, a 2 x 5 grid of 4 m slots) flying a racetrack three times:
# two 1.2 km straights joined by 180-degree turns at each end, looped. Local metres about home.
name: racetrack_ten
description: >-
  dense_ten's start and slots; a 1.2 km x 400 m racetrack (two reversals a lap) flown in a
  loop at 18 m/s; tuned inner loops; 3 laps in about 480 s.
duration_s: 480
seed: 0
home: {lat_deg: 30.0, lon_deg: 120.0, alt_m: 0.0}
cruise_speed_mps: 18.0
vehicle: {gains: tuned}
guidance: slots
drones:  # as dense_ten: the 4 m grid shrunk to 2.5 m, plus noise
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
# A lap: north 1.2 km, reversal to the right (east), south 1.2 km, reversal back: 2.4 km of
# straights plus two turns, about 160 s at 18 m/s.
route:
  - {x_m: 0.0, y_m: 0.0, alt_m: 300.0}
  - {x_m: 1200.0, y_m: 0.0, alt_m: 300.0}
  - {x_m: 1200.0, y_m: 400.0, alt_m: 300.0}
  - {x_m: 0.0, y_m: 400.0, alt_m: 300.0}
mission: {end: loop}
apf: {r_min_m: 2.0, r_max_m: 10.0, desired_distance_m: 4.0, b: 1.0, c: 1.0}
topology: {edges: null}
formation:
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
