# Primary config of nhstab-run (docs/configs.md). One folder per swappable thing; a thesis case
# (case=bs_ppr_1 ... asmcbf_fl_1) is a `_global_` preset that picks plant, controller and IC.
#
# The run id hashes exactly plant, controller, fidelity, disturbance, ic, sim and metrics, and
# belief and uncertainty when they are set (docs/architecture.md); case, store, sweep, report
# and hydra are metadata.
defaults:
  - nhstab_schema          # structured schema (runner/schema.py): types and keys checked
  - plant: ppr
  - controller: backstepping
  - fidelity: thesis
  - disturbance: none
  - ic: fixed
  - sim: default
  - metrics: default
  - belief: none           # the plant parameters the controller believes (physical only)
  - uncertainty: none      # random perturbations of the plant / input gains (issue 13)
  - store: default
  - report: default
  - case: none
  # specializing config: gains that depend on the case *and* the law (gains/<case>_<law>.yaml);
  # a law without a file for the chosen case keeps its own defaults (controller/<law>.yaml)
  - optional gains: ${case}_${controller}
  # the batched sweeper (hydra_plugins/.../batched_sweeper.py): runs in vectorized batches,
  # no job directories; hydra/sweeper=per_job for one Hydra job per run (and a Hydra
  # launcher: nhstab-run picks per_job itself for hydra/launcher=joblib|submitit_*|ray)
  - override hydra/sweeper: batched
  - _self_

sweep:
  id: null        # sweep id of a -m run; nhstab-run generates one unless you set it
  dry_run: false  # set by `nhstab-run -m ... --dry-run`

hydra:
  job:
    chdir: false
  # the console handler keeps a sweep's progress bar on its own line and shows the per-job
  # lines (logger nhstab.job, Hydra's "#N : overrides") only at DEBUG, e.g. with
  # hydra.verbose=nhstab.job; the job's log file keeps them (runner/app.py, ConsoleHandler)
  job_logging:
    handlers:
      console:
        class: runner.app.ConsoleHandler
  hydra_logging:
    handlers:
      console:
        class: runner.app.ConsoleHandler
