# Still air (the default, so default figures stay comparable). environment=windy turns wind on.
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (EnvironmentConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
