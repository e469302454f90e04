# A constant bias b on the x6 channel, x6' = x3 v1 + w - b (notes §4; acts at thesis fidelity
# only). b = 0.5 is illustrative. With adaptation=leakage the backstepping law settles at a
# steady offset x5 = -b k7/(k5^2 k7 + k5 k6 k7 + k5 + k7); adaptation=oracle removes it.
defaults:
  - disturbance_schema
  - _self_
terms: []
bias: 0.5
