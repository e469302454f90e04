# The thesis's disturbances on x2, x4, x6 (thesis §5.1.3, notes §4):
#   d1 = 0.61 sin 10t + 0.1 x1^2,  d2 = 0.6 sin 20t + x2^2 sin 50t,
#   d3 = 0.5 sin 30t - 0.3 x1^2 cos 2t
# Each term is coef * state^power * kind(omega t + phase), kind in sin | cos | const.
# disturbance.scale=alpha multiplies every term (and the bias) by alpha >= 0 (default 1; the
# robustness study's disturbance family, docs/robustness.md).
defaults:
  - disturbance_schema
  - _self_
terms:
  - {channel: d1, coef: 0.61, kind: sin, omega: 10.0}
  - {channel: d1, coef: 0.1, kind: const, state: x1, power: 2}
  - {channel: d2, coef: 0.6, kind: sin, omega: 20.0}
  - {channel: d2, coef: 1.0, kind: sin, omega: 50.0, state: x2, power: 2}
  - {channel: d3, coef: 0.5, kind: sin, omega: 30.0}
  - {channel: d3, coef: -0.3, kind: cos, omega: 2.0, state: x1, power: 2}
bias: 0.0
