# B2: adaptive sliding mode control, Algorithm 1 (thesis §5.1.1; notes §4). Gains k1..k5 > 0,
# surface coefficients c1 = c2 = 3 from (d/dt + 1)^3. Defaults: the thesis's first free-link
# simulation (case asmc_fl_1); other cases set theirs in gains/<case>_asmc.yaml.
_target_: nhstab.ASMC
k1: 1.3
k2: 2.0
k3: 1.0
k4: 1.6
k5: 1.5
c1: 3.0
c2: 3.0
switch:
  kind: sign      # sign (thesis) | sat (boundary layer width) | tanh (width)
  width: 0.05
adaptation: leakage
