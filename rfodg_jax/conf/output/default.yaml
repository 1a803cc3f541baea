# Where and how the dataset is written.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (OutputConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
