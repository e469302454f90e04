# @package controller
# Gains of backstepping in thesis case bs_ppr_2: thesis ch. 4, simulation 2 (figs 4.4-4.5) (notes §4).
k1: 1.3
k2: 2.2
k3: 1.0
k4: 3.0
k5: 1.0
k6: 1.8
k7: 1.7
