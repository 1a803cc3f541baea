defaults:
  - mixed
  - _self_
name: lemniscate
types: [lemniscate]
speed_mps: [2.0, 5.0]  # peak speed ≈ 2 r·ω
