# B3: ASMC with basis-function disturbance estimation (thesis §5.1.3; notes §4). Gains c, k,
# M > 0 (the thesis's values, case asmcbf_fl_1); one list of frequencies (rad/s) per channel
# d1, d2, d3 with separate sine and cosine weights.
_target_: nhstab.ASMCBF
c: 1.0
k: 1.5
M: 2.0
frequencies:
  - [10.0]
  - [20.0]
  - [30.0]
switch:
  kind: sign
  width: 0.05
adaptation: leakage   # leakage | oracle (what thesis fig. 5.13 needs, notes §4)
