# Random uncertainty of one run (issue 13, docs/robustness.md): each perturbed quantity is its
# nominal value times (1 + delta * u_i), u_i uniform on [-1, 1], the unit vector u drawn from
# `seed` alone, so that the draw of seed s is the same at every delta (common random numbers).
#   plant:      the plant's physical parameters (free link: m, I, d; PPR: m1, m2, m3, d3, I3,
#               l3, from which a1..a4 follow; notes §2-3) around the controller's belief;
#               physical fidelity only
#   input_gain: the gain of every input channel the loop applies ((v1, v2, w) at thesis,
#               (v1, v2) at chained, the two forces at physical)
# A Monte Carlo study is one sweep: `-m uncertainty=random uncertainty.seed=range(200)`.
defaults:
  - random_schema
  - _self_
kind: random
delta: 0.1        # relative error, 0 <= delta < 1 (0 is the nominal run itself)
seed: 0           # integer >= 0: which unit draw
perturb: [plant]  # any of plant, input_gain
