# No random uncertainty: the plant is the config's plant, the inputs are applied as computed.
defaults:
  - none_schema
  - _self_
kind: none
