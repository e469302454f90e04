# Settling band max(eps_rel ||x(0)||_inf, eps_abs); sliding surfaces use eps_abs (notes §6).
defaults:
  - metrics_schema
  - _self_
eps_rel: 0.02
eps_abs: 0.01
