# Plant B: planar PPR manipulator driven at the end effector (thesis §3.5, notes §3).
# Parameters are illustrative (no source gives values): a1 = m1+m2+m3, a2 = m2+m3,
# a3 = I3 + m3 d3^2, a4 = m3 d3 with m = (1.0, 0.8, 0.5), d3 = 0.2, I3 = 0.01.
_target_: nhstab.PPR
a1: 2.3
a2: 1.3
a3: 0.03
a4: 0.1
l3: 0.5
domain_margin: 0.017453292519943295   # 1 degree (rad): how close |q3| may come to pi/2
