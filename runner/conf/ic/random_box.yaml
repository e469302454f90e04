# A random IC drawn uniformly from the box [low, high] (thesis notation [x, y, theta, x', y',
# theta']) by numpy.random.default_rng(seed): reproducible from the seed and the bounds alone.
# The default box is the one of notes §5 (|x|, |y| <= 1, |theta| <= 0.5, |rates| <= 0.5).
defaults:
  - random_box_schema
  - _self_
kind: random_box
seed: 0
low: [-1.0, -1.0, -0.5, -0.5, -0.5, -0.5]
high: [1.0, 1.0, 0.5, 0.5, 0.5, 0.5]
mapping: null
