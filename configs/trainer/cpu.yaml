# Lightning Trainer arguments (passed through as keyword arguments).
accelerator: cpu
devices: 1
max_steps: 400
max_epochs: -1
val_check_interval: 200
check_val_every_n_epoch: null
limit_val_batches: 1.0
num_sanity_val_steps: 0
precision: 32-true
gradient_clip_val: 10.0
log_every_n_steps: 10
deterministic: false
