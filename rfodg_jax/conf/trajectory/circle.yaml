defaults:
  - mixed
  - _self_
name: circle
types: [circle]
speed_mps: [4.0, 10.0]  # constant along a circle
