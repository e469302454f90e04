# @package _global_
# Thesis case asmc_fl_2: thesis §5.1.1, simulation 2 (technical notes §4).
# Claim: settles in < 8 s; sliding surfaces s -> 0 in about 5 s (shown, not judged).
# trivial_ic: the IC is the origin, so the claim holds trivially (notes §4).
# Gains: gains/asmc_fl_2_asmc.yaml (picked by the specializing config in config.yaml).
defaults:
  - override /plant: free_link
  - override /controller: asmc
  - override /disturbance: none
  - override /ic: fixed

case:
  name: asmc_fl_2
  claimed_settling_s: 8.0
  claimed_surface_s: 5.0
  trivial_ic: true

ic:
  # [x, y, theta, x', y', theta'] in thesis notation
  values: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
