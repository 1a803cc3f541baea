# Geometric SE(3) tracking controller with flatness feed-forward; gains as natural frequencies.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (ControllerConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_

name: se3
