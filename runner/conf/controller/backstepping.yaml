# B1: integral backstepping (thesis ch. 4; notes §4). Gains k1..k7 > 0. Defaults: the thesis's
# first PPR simulation (case bs_ppr_1); other cases set theirs in gains/<case>_backstepping.yaml.
_target_: nhstab.Backstepping
k1: 1.0
k2: 2.1
k3: 2.0
k4: 2.7
k5: 1.2
k6: 1.0
k7: 1.2
x1d: 0.0          # setpoint (x1d, x3d, x5d); the thesis stabilizes the origin
x3d: 0.0
x5d: 0.0
adaptation: leakage   # leakage (implementable) | oracle (thesis's error dynamics, non-causal)
