# A fixed initial condition in thesis notation [x, y, theta, x', y', theta'] (notes §1).
# mapping: positional ((x, y, theta) -> (x1, x3, x5), rates -> (x2, x4, x6)) | chart (through
# the plant's chart) | null = the fidelity's default (positional at thesis and chained, chart at
# physical). The default values are an illustrative nonzero IC; the case presets set theirs.
defaults:
  - fixed_schema
  - _self_
kind: fixed
values: [0.5, 0.3, 0.2, 0.0, 0.0, 0.0]
mapping: null
