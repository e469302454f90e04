# @package _global_
# Thesis case bs_ppr_2: thesis ch. 4, simulation 2 (figs 4.4-4.5) (technical notes §4).
# Claim: settles in < 7 s.
# Gains: gains/bs_ppr_2_backstepping.yaml (picked by the specializing config in config.yaml).
defaults:
  - override /plant: ppr
  - override /controller: backstepping
  - override /disturbance: none
  - override /ic: fixed

case:
  name: bs_ppr_2
  claimed_settling_s: 7.0
  claimed_surface_s: null
  trivial_ic: false

ic:
  # [x, y, theta, x', y', theta'] in thesis notation
  values: [0.0, 0.0, 0.0, 0.3, 0.0, 0.0]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
