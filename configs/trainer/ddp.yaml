# All GPUs of each node, across num_nodes nodes (see docs/scaling.md).
defaults:
  - gpu
  - _self_
devices: -1
num_nodes: 1
strategy: ddp
sync_batchnorm: true
