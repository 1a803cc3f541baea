# Parametric flights: circles (paper Eq. 1) and lemniscates (Eq. 2), drawn per flight.
name: mixed
types: [circle, lemniscate]   # drawn uniformly per flight
num_flights: 8                 # sized so the default job finishes in under a minute on a 2-core CPU; scale up freely
first_flight_id: 0            # flight ids are first_flight_id .. first_flight_id + num_flights - 1
duration_s: 60.0              # per flight; or set loops or distance_m (and duration_s: null)
loops: null                   # number of full loops (2π/ω each) per flight
distance_m: null              # [low, high]: each flight flies a path length drawn in this range, m
radius_m: [40.0, 150.0]       # r
speed_mps: [3.0, 6.0]         # r·ω (a lemniscate peaks at ≈ 2 r·ω)
tilt_deg: [0.0, 15.0]         # angle of the normal n from vertical
heading_deg: [0.0, 360.0]     # turn of v1 about n
clearance_m: [40.0, 70.0]     # minimum height above terrain along the whole path
margin_m: 100.0               # the path stays this far inside the region
max_mean_agl_m: 110.0         # mean height above terrain, so the 120 m LiDAR mostly reaches the ground
max_speed_mps: 12.0           # limits of what the vehicle is asked to track
max_accel_mps2: 4.0
max_attempts: 64              # candidates drawn per flight before placement fails
terrain_elevation_m: null     # [low, high] m AMSL: the terrain under the whole path stays in this band (e.g. valleys)
