# Two CPU processes with the gloo backend: simulates multi-GPU DDP on any machine.
defaults:
  - cpu
  - _self_
devices: 2
strategy: ddp
