# The evaluation (rfodg-evaluate <dataset>, or after the job with after_generate: true).
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (EvaluateConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
