# Tuning study `nhstab tune sigma_process_box_ppr` (docs/tuning.md): the sigma-process law
# (notes §5) on the ppr plant at `physical` fidelity over the 100-IC box of notes §5
# (ic=random_box, seeds 0..99), no disturbance, 25 s. NSGA-II (one generation per ask-batch)
# searches lam < k, the phase-0 gains c, kp, kd for the Pareto front of the worst case over
# the 100 ICs of max |theta| (deg), settling time (s) and peak force (N); every run of a trial
# must settle (constraint). The xi-loop poles keep their defaults.
experiment: [plant=ppr, controller=sigma_process, fidelity=physical, disturbance=none,
             ic=random_box, sim.horizon=25, sim.store_trajectory=false]
tune:
  over:
    ic.seed: range(100)
  params:
    controller.lam: tag(log, interval(0.2, 1.5))
    controller.k: tag(log, interval(1.6, 8))
    controller.c: tag(log, interval(0.2, 3))
    controller.kp: tag(log, interval(0.5, 20))
    controller.kd: tag(log, interval(0.5, 20))
  objectives: [max_abs_theta_deg, settling_s, peak_force]
  aggregate: max
  constraints: [settled]
  trials: 96
  batch: 16
  seed: 0
