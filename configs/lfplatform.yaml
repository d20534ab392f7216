# Primary config of the `lfplatform` command. Every group is chosen as `group=NAME` (the CLI also takes
# `+fusion=NAME`, `+curriculum=NAME`, `+head=NAME` and drops the +); sweeps use Hydra's syntax
# (`-m fusion=choice(early,late)`, `fusion=glob(*)`, `seed=range(3)`).
# _self_ comes first so that group configs (e.g. data=nuscenes setting its evaluation protocol) override the
# values below; experiment configs come after the groups and override them, debug configs come last.
defaults:
  - _self_
  - data: sim_small
  - model: small
  - fusion: proposed
  - curriculum: uncertainty
  - head: vehicle
  - trainer: cpu
  - logger: wandb
  - callbacks: default
  - experiment: null
  - debug: null

seed: 42
# Checkpoint to start from: a path, or `last` for the newest last.ckpt under output_root (resume).
ckpt_path: null
# `fit` writes checkpoints/last.ckpt (the latest state) at every validation and at the end; set N to write it
# every N optimiser steps as well (a fast_dev_run writes none). checkpoints/best-step=<N>.ckpt holds the best validation by the headline AP
# (callbacks.best_checkpoint.monitor, default val/AP/vehicle, mode max).
checkpoint_every_n_steps: null
# Where runs go: every run gets its own directory <output_root>/<run_name>.
output_root: outputs
run_name: ${now:%Y-%m-%d_%H-%M-%S}
# How the run shows on a W&B dashboard (configs/logger/wandb.yaml reads them; TensorBoard separates runs by
# directory): `lfplatform ablate` sets group <study>/<row> (the seeds of one row), tags study:, row:, seed:,
# stage: and the title <study>/<row>/seed<k>/<stage>. A -m sweep job is titled and tagged by its overrides.
run_group: null
run_tags: []
run_title: null
# `lfplatform data generate`: output folder. `lfplatform predict`: input (split name `val`/`test`, a data
# preset's split, or an MCAP file) and output file.
out: null
input: test
output: null

# Training diagnostics on the dashboard: every this many steps, the gradient norm that L_cls and lambda L_reg
# each send to the shared layers (train/grad_norm_shared_cls|reg; two extra backward passes). 0: off.
diagnostics:
  grad_norm_every: 50

evaluation:
  # Region of interest: atg4d (144 x 80 m), nuscenes (100 x 100 m) or full (240 m circle).
  roi: full
  # AP IoU thresholds and forecast recall points per class (the paper's Section IV protocol).
  ap_iou: {vehicle: 0.7, pedestrian: 0.5, bicycle: 0.5}
  forecast_recall: {vehicle: 0.8, pedestrian: 0.8, bicycle: 0.6}
  forecast_iou: 0.5
  forecast_times: [0.0, 1.0, 3.0]
  # Difficulty levels (Waymo's convention) as the fewest LiDAR points in the box at t = 0: AP, recall and L2 are
  # reported per level ("LEVEL_2/AP/vehicle"); the headline level's figures also go without the prefix
  # ("AP/vehicle"). levels: {} evaluates every ground truth as one level.
  levels: {LEVEL_1: 6, LEVEL_2: 1}
  headline_level: LEVEL_1
  # Forecast L2 is also split by the ground truth's motion: "moving" when its centre moves at least this many
  # metres from t = 0 within the reported horizon ("vehicle/l2@3.0s/moving"), else "static".
  moving_threshold: 1.0
  # Calibration of the predicted Laplace on the box `corners` (the paper's) or `centres`.
  calibration_points: corners
  # Forecast that validate/test score: `model`, or `zero_motion` (the detector's t = 0 boxes held still: a
  # reference that shows how much of the L2 error is motion).
  forecast: model
  # Validation batches whose images and BEV plots go to the dashboard each validation epoch (and, when >= 1,
  # the first batch's frame as a 3D view: points with predicted and true boxes, W&B Object3D / TensorBoard mesh).
  log_images: 1

hydra:
  run:
    dir: ${output_root}/${run_name}
  sweep:
    dir: ${output_root}/multirun/${run_name}
    subdir: ${hydra.job.num}
  job:
    chdir: false
    config:
      override_dirname:
        # the multirun job's W&B title and tag: what it sweeps, not where it writes
        exclude_keys: [hydra.run.dir, hydra.sweep.dir, ckpt_path, run_group, run_tags, run_title]
  help:
    app_name: lfplatform
    header: |
      lfplatform: range-view LiDAR detection and motion forecasting (LaserFlow).
      Usage: lfplatform fit|validate|test|predict [overrides]   (see `lfplatform --help` for all commands)
    footer: |
      Choose a group with group=NAME, e.g. fusion=early (or +fusion=early: the CLI drops the + for the top-level
      groups above; model/loss=paper takes no +). Sweep with -m: fusion=choice(early,late), fusion=glob(*), seed=range(3).
      Any Lightning Trainer argument: trainer.ARG=VALUE (e.g. trainer.fast_dev_run=true); debug=fdr runs
      fast_dev_run on a tiny dataset. Loggers and callbacks are _target_ configs: logger.entity=TEAM,
      logger.tags=[a,b], callbacks.best_checkpoint.monitor=val/loss callbacks.best_checkpoint.mode=min.
      Powered by Hydra (https://hydra.cc). Use --hydra-help to view Hydra specific help.
    template: |
      ${hydra.help.header}
      == Config groups ==
      $APP_CONFIG_GROUPS
      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
