defaults:
  - mixed
  - _self_
name: circle
types: [circle]
