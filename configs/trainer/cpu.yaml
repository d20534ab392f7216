# Lightning Trainer arguments (passed through as keyword arguments). Sized so that bare `lfplatform fit`
# (data generation included) finishes within 15 minutes on 2 CPU cores: with 600 steps it took 847 s alone
# on a 2-core AMD EPYC (docs/results.md, "The 600-step fit"), and 499 s on the faster one of 2026-12-25 with
# the range change (docs/results.md, "The range change").
accelerator: cpu
devices: 1
max_steps: 600
max_epochs: -1
val_check_interval: 600      # in optimiser steps (check_val_every_n_epoch: null); the last step is validated
check_val_every_n_epoch: null
limit_val_batches: 25
num_sanity_val_steps: 0
precision: 32-true
gradient_clip_val: 10.0
log_every_n_steps: 10
deterministic: false
# Speed only (lfplatform.model.runtime; the same results either way): NHWC convolutions, torch's intra-op
# threads (0: one per core), the loader workers' niceness, torch.compile of the network forward.
runtime:
  channels_last: true
  intra_op_threads: 0
  loader_nice: 0
  compile: false
  compile_mode: default
