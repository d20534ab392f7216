# Lightning callbacks of `lfplatform fit`, one `_target_` each; a ModelCheckpoint without dirpath writes to
# <run_dir>/checkpoints. Change one (callbacks.best_checkpoint.monitor=val/loss callbacks.best_checkpoint.mode=min),
# drop one (~callbacks.model_summary) or add one (+callbacks.stop._target_=lightning.pytorch.callbacks.EarlyStopping
# +callbacks.stop.monitor=val/AP/vehicle +callbacks.stop.mode=max). lfplatform's own callbacks (last.ckpt, the
# curriculum's alpha, the training counters, the progress bar) are always added.
best_checkpoint:        # checkpoints/best-step=<N>.ckpt: the best validation so far by the headline AP
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  filename: best-{step}
  monitor: val/AP/vehicle
  mode: max
  save_top_k: 1
  save_last: false
learning_rate:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
model_summary:
  _target_: lfplatform.training.console.ModelSummaryTable   # Rich's summary without the FLOPs column
  max_depth: 2
