# @package _global_
# debug=fdr: Lightning's fast_dev_run (one training and one validation batch, no checkpoints or loggers) on a
# tiny simulated dataset and network: a check that the whole pipeline runs, in about a minute on 2 CPU cores.
data:
  num_sweeps: 3
  batch_size: 2
  num_workers: 0
  source:
    workers: 1
    num_scenes: {train: 2, val: 1, test: 1}
    sim: {num_sweeps: 12}
model:
  backbone: {channels: 8, num_stages: 2}
trainer:
  fast_dev_run: true
