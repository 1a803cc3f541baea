# A generic 1.5 kg quadrotor (X layout, PX4 motor order), thrust-to-weight ≈ 2.2.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (VehicleConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_

name: quad_1p5kg
