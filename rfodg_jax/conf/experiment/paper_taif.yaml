# @package _global_
# The paper's experiment (OS-RFODG, Tables 4-6): circle and lemniscate flights of 3-15 km over the
# real SRTM DEM of the Taif / Makkah escarpment, in its valleys (terrain 750-1040 m AMSL), then
# the evaluation. The DEM comes from the shared data folder ($RFODG_SHARED_DATA, else
# ../shared/data); any other path: terrain.dem=/path/to/dem.tif
#   python scripts/generate.py experiment=paper_taif
defaults:
  - override /terrain: taif_srtm
  - override /trajectory: mixed
  - _self_

trajectory:
  name: paper_taif
  num_flights: 6                    # six, like the paper's elevation-profile figures (Figs. 7-12)
  duration_s: null
  distance_m: [3000.0, 15000.0]     # the paper's Table 4 spans about 3-15 km per flight
  terrain_elevation_m: [750.0, 1040.0]
  radius_m: [150.0, 400.0]
  speed_mps: [4.5, 6.0]             # r·ω: circles fly at this, lemniscates peak at ≈ 2 r·ω (9-12 m/s)
  tilt_deg: [0.0, 10.0]
  clearance_m: [40.0, 60.0]
  max_mean_agl_m: 100.0             # keep the 120 m LiDAR on the ground
  max_attempts: 1024                # the valley band rejects most candidates

physics:
  batch_size: 16

output:
  dir: rfodg_output/paper_taif-seed${seed}

evaluate:
  after_generate: true
  sift:
    frames_per_flight: 8
  plots:
    profiles: 6
