defaults:
  - cpu
  - _self_
accelerator: gpu
devices: 1
precision: bf16-mixed
max_steps: 100000
val_check_interval: 5000
limit_val_batches: 1.0
