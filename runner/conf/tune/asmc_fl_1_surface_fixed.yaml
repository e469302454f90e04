# Tuning study `nhstab tune asmc_fl_1_surface_fixed` (docs/tuning.md): thesis case asmc_fl_1
# (claim: settles in < 7 s; 8.66 s with the thesis gains, notes §4) with the thesis's sliding
# surface c1 = c2 = 3 fixed; TPE searches the gains k1..k5 (> 0; log scale) for the shortest
# settling time (notes §6), every candidate required to settle within the 20 s horizon.
experiment: [case=asmc_fl_1, sim.horizon=20]
tune:
  params:
    controller.k1: tag(log, interval(0.05, 50))
    controller.k2: tag(log, interval(0.05, 50))
    controller.k3: tag(log, interval(0.05, 50))
    controller.k4: tag(log, interval(0.05, 50))
    controller.k5: tag(log, interval(0.05, 50))
  objectives: [settling_s]
  aggregate: max
  constraints: [settled]
  trials: 512
  batch: 64
  seed: 0
