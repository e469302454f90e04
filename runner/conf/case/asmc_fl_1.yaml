# @package _global_
# Thesis case asmc_fl_1: thesis §5.1.1, simulation 1 (technical notes §4).
# Claim: settles in < 7 s; sliding surfaces s -> 0 in about 5 s (shown, not judged).
# Gains: the asmc defaults (controller/asmc.yaml), which are this case's.
defaults:
  - override /plant: free_link
  - override /controller: asmc
  - override /disturbance: none
  - override /ic: fixed

case:
  name: asmc_fl_1
  claimed_settling_s: 7.0
  claimed_surface_s: 5.0
  trivial_ic: false

ic:
  # [x, y, theta, x', y', theta'] in thesis notation; x(0) = -pi
  values: [-3.141592653589793, -0.8, 0.2, -0.8, -6.0, 2.5]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
