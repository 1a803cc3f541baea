# Parametric flights: circles (paper Eq. 1) and lemniscates (Eq. 2), drawn per flight.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (TrajectoryConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_

name: mixed
