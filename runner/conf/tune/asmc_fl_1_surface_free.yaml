# Tuning study `nhstab tune asmc_fl_1_surface_free` (docs/tuning.md): thesis case asmc_fl_1 as in
# asmc_fl_1_surface_fixed, with the sliding-surface coefficients c1, c2 searched too (the thesis
# takes c1 = c2 = 3 from (d/dt + 1)^3, thesis §5.1.1).
experiment: [case=asmc_fl_1, sim.horizon=20]
tune:
  params:
    controller.k1: tag(log, interval(0.05, 50))
    controller.k2: tag(log, interval(0.05, 50))
    controller.k3: tag(log, interval(0.05, 50))
    controller.k4: tag(log, interval(0.05, 50))
    controller.k5: tag(log, interval(0.05, 50))
    controller.c1: tag(log, interval(0.2, 20))
    controller.c2: tag(log, interval(0.2, 20))
  objectives: [settling_s]
  aggregate: max
  constraints: [settled]
  trials: 512
  batch: 64
  seed: 0
