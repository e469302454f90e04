# @package _global_
# Chained form with the virtual third input w applied, as the thesis assumes (notes §1).
fidelity: thesis
