# @package _global_
# The true two-input chained form: w is computed and recorded, not applied (notes §1).
fidelity: chained
