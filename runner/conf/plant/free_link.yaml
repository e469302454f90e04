# Plant A: 3-DOF manipulator with a free joint (thesis §3.4, notes §2).
# Parameters are illustrative (no source gives values); gamma = d + I/(m d) = 0.7.
_target_: nhstab.FreeLink
m: 1.0
I: 0.1
d: 0.5
domain_margin: 0.017453292519943295   # 1 degree (rad): how close |theta| may come to pi/2
