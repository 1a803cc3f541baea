# The sensor suite (defaults from the paper / OS-RFODG; units in the names).
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (SensorsConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
