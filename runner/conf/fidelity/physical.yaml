# @package _global_
# The manipulator's own dynamics under forces; the controller acts through the chart and the
# input map (notes §1). ICs are mapped through the chart (ic.mapping must be chart or null).
fidelity: physical
