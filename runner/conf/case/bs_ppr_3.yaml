# @package _global_
# Thesis case bs_ppr_3: thesis ch. 4, simulation 3 (figs 4.6-4.7) (technical notes §4).
# Claim: settles in < 6 s.
# Gains: gains/bs_ppr_3_backstepping.yaml (picked by the specializing config in config.yaml).
defaults:
  - override /plant: ppr
  - override /controller: backstepping
  - override /disturbance: none
  - override /ic: fixed

case:
  name: bs_ppr_3
  claimed_settling_s: 6.0
  claimed_surface_s: null
  trivial_ic: false

ic:
  # [x, y, theta, x', y', theta'] in thesis notation
  values: [0.0, 1.0, -0.6, -1.0, 0.1, 0.0]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
