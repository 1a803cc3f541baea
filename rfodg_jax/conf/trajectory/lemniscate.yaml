defaults:
  - mixed
  - _self_
name: lemniscate
types: [lemniscate]
speed_mps: [3.0, 6.0]  # peak speed ≈ 2 r·ω
