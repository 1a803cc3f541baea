# Wind, turbulence and gusts on every flight, drawn per flight from (seed, flight_id) (docs/physics.md).
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (WindConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_

wind:
  enabled: true
  speed_mps: [2.0, 8.0]          # mean wind at reference_height_m
  profile: log                   # in height above the terrain
  turbulence: light              # Dryden, MIL-F-8785C
  turbulence_scale: [0.5, 1.0]   # σ multiplier drawn per flight
  gusts_per_min: 1.0             # 1 − cos discrete gusts, Poisson onsets
