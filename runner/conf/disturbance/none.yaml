# No disturbance.
defaults:
  - disturbance_schema
  - _self_
terms: []
bias: 0.0
