# @package _global_
# High-altitude visual geo-localization flights in the spirit of UAV-VisLoc (Xu et al., 2024: nadir
# frames from 400-2000 m above ground, matched against satellite orthophotos): circles and
# lemniscates 400-1500 m above the terrain (the path's lowest point; its mean stays under 2000 m),
# the downward (nadir) camera, a long-range laser altimeter, frames filtered by their ground
# footprint (render.texture_filter: trilinear, the default), then the evaluation with its
# image-to-map check. It sets no terrain: it flies the default region, or any DEM + orthophoto:
#   python scripts/generate.py experiment=high_altitude
#   python scripts/generate.py experiment=high_altitude terrain.dem=dem.tif terrain.ortho=ortho.tif
# The region must be larger than the flights plus the frames' footprints (≈ 1.2 × AGL wide at the
# default 60° field of view): trajectory.margin_m keeps the paths 1 km inside it.
defaults:
  - _self_

trajectory:
  name: high_altitude
  num_flights: 8
  duration_s: 120.0
  radius_m: [300.0, 900.0]
  speed_mps: [5.0, 8.0]             # r·ω; lemniscates peak at ≈ 2 r·ω
  tilt_deg: [0.0, 5.0]
  clearance_m: [400.0, 1500.0]      # the path's lowest height above the terrain
  max_mean_agl_m: 2000.0
  margin_m: 1000.0
  max_speed_mps: 16.0
  max_attempts: 256

sensors:
  lidar:
    max_range_m: 2500.0             # a long-range laser altimeter, not the 120 m rangefinder
    march_steps: 512                # ≈ 5 m samples before bisection over the longer range

render:
  depth_scale_m: 0.05               # if render.depth=true: 5 cm counts reach 3.3 km in 16 bits

output:
  dir: rfodg_output/high_altitude-seed${seed}

evaluate:
  after_generate: true
  sift:
    frames_per_flight: 4
    margin_m: 100.0                 # the map crop's slack around the footprint (a position prior)
