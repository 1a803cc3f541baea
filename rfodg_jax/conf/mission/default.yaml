# User-defined missions, flown with trajectory=mission:
#   python scripts/generate.py trajectory=mission mission.file=path/to/plan.plan mission.relocate=true
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (MissionConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
