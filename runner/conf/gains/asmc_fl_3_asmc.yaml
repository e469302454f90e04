# @package controller
# Gains of asmc in thesis case asmc_fl_3: thesis §5.1.1, simulation 3 (notes §4).
k1: 1.0
k2: 1.2
k3: 2.7
k4: 1.4
k5: 1.0
