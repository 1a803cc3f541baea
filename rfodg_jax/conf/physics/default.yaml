# Physics: engine, rate, crash check, batch sizes.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (PhysicsConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
