# @package controller
# Gains of asmc in thesis case asmc_fl_2: thesis §5.1.1, simulation 2 (notes §4).
k1: 1.0
k2: 2.2
k3: 1.7
k4: 1.0
k5: 1.1
