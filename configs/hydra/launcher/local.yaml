# Local processes through submitit: the same code path as SLURM, for testing.
defaults:
  - submitit_local
  - _self_
timeout_min: 60
nodes: 1
tasks_per_node: 1
gpus_per_node: 0
cpus_per_task: 1
