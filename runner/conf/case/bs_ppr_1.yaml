# @package _global_
# Thesis case bs_ppr_1: thesis ch. 4, simulation 1 (figs 4.2-4.3) (technical notes §4).
# Claim: settles in < 8 s.
# Gains: the backstepping defaults (controller/backstepping.yaml), which are this case's.
defaults:
  - override /plant: ppr
  - override /controller: backstepping
  - override /disturbance: none
  - override /ic: fixed

case:
  name: bs_ppr_1
  claimed_settling_s: 8.0
  claimed_surface_s: null
  trivial_ic: false

ic:
  # [x, y, theta, x', y', theta'] in thesis notation; x(0) = pi
  values: [3.141592653589793, 1.8, -1.2, 1.0, 0.5, -0.5]
  mapping: null   # positional at thesis/chained, chart at physical (notes §1)
