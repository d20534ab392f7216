# TensorBoard (<run_dir>/tensorboard), besides the CSV log (<run_dir>/csv/metrics.csv) that every run writes.
_target_: lightning.pytorch.loggers.TensorBoardLogger
name: tensorboard
version: ""
