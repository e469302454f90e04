# @package _global_
# Thesis case asmc_fl_3: thesis §5.1.1, simulation 3 (technical notes §4).
# Claim: settles in < 6 s; sliding surfaces s -> 0 in about 3 s (shown, not judged).
# Gains: gains/asmc_fl_3_asmc.yaml (picked by the specializing config in config.yaml).
defaults:
  - override /plant: free_link
  - override /controller: asmc
  - override /disturbance: none
  - override /ic: fixed

case:
  name: asmc_fl_3
  claimed_settling_s: 6.0
  claimed_surface_s: 3.0
  trivial_ic: false

ic:
  # [x, y, theta, x', y', theta'] in thesis notation
  values: [0.0, 0.01, 0.6, 0.0, 1.2, -0.25]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
