# @package controller
# Gains of backstepping in thesis case bs_ppr_3: thesis ch. 4, simulation 3 (figs 4.6-4.7) (notes §4).
k1: 1.4
k2: 1.2
k3: 2.0
k4: 1.5
k5: 1.2
k6: 2.8
k7: 2.0
