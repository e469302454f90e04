# The controller believes the plant (issue 13, docs/robustness.md): no belief error.
# A belief is a mapping of the plant's own parameters, e.g. `+belief.m=1.2` (partial: the rest
# are the plant's) or `belief=free_link belief.m=1.2` (a full preset). It acts at physical
# fidelity only: the controller maps (q, q') through the belief's chart and converts (v1, v2)
# to forces with its input map, while the plant integrates its true parameters (notes §1-3).
{}
