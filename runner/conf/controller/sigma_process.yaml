# sigma-process / nonregular feedback (notes §5; beyond the thesis): stabilizes the true
# two-input chained form. lam > 0, k > lam, four distinct negative poles for the xi loop;
# phase-0 approach gains kp, kd to x1* = c sgn(x1(0)); eps: null means 0.2 c.
_target_: nhstab.SigmaProcess
lam: 1.0
k: 3.0
poles: [-2.0, -2.5, -3.0, -3.5]
c: 1.0
kp: 4.0
kd: 4.0
eps: null
eps_abs: 0.01
