# User-defined missions, flown with trajectory=mission:
#   python scripts/generate.py trajectory=mission mission.file=path/to/plan.plan mission.relocate=true
file: null                 # QGroundControl .plan, KML (LineString / gx:Track) or CSV (lat, lon, alt[, speed, alt_ref]);
                           # or a list of them: flight i flies file[i mod n] (many missions in one batch)
num_flights: 1             # flights of the mission in the dataset (randomised below when > 1)
relocate: false            # true: fly the mission's shape over this region (home at relocate_to_m / the centre)
relocate_to_m: null        # [x, y] world metres for the home when relocating; null: the region centre
# randomisation, drawn per flight from (seed, flight_id):
offset_m: 0.0              # shift the whole mission by up to this, uniform in a disc
rotate_deg: [0.0, 0.0]     # turn it about home
speed_scale: [1.0, 1.0]    # scale its speeds
altitude_offset_m: [0.0, 0.0]  # raise / lower every waypoint
# interpretation:
speed_mps: null            # cruise speed; null: the plan's hoverSpeed (multirotor), else 5 m/s
loiter_unlimited_s: 30.0   # how long an unlimited / turns loiter holds
land_agl_m: 3.0            # a land or return-to-launch ends this far above the ground
stop_s: 2.0                # least stop at a hold waypoint (time for the yaw to turn)
margin_m: 20.0             # waypoints must lie this far inside the DEM
max_speed_mps: 12.0        # feasibility limits the reference is slowed to
max_accel_mps2: 4.0
