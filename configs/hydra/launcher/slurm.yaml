# SLURM through Hydra's submitit launcher: `lfplatform fit -m hydra/launcher=slurm trainer=ddp trainer.devices=8 ...`.
# One task per GPU: tasks_per_node must equal trainer.devices, and nodes trainer.num_nodes (see docs/scaling.md).
defaults:
  - submitit_slurm
  - _self_
timeout_min: 1440
nodes: ${trainer.num_nodes}
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
cpus_per_task: 8
mem_gb: 64
partition: null
setup: []
