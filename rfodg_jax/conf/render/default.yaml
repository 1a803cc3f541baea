# The rendering stage: RGB (and optional depth) frames of the camera, ray-marched through the
# textured heightfield; appearance variations off by default.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (RenderConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
