# @package _global_
# The CPU recipe on the CPU benchmark that met the three test-split targets (LEVEL_1 vehicles, proposed model):
# AP at 0.7 IoU 62.5 %, moving-vehicle L2 at 3 s 0.43 x zero motion, corner miscalibration 0.032 / 0.038, one
# seed, 2026-12-25 (docs/results.md, "2,500 and 3,000 steps of the range change"):
#   lfplatform fit experiment=simbench_cpu
# 3,000 steps take about 70 minutes alone on 2 cores of the AMD EPYC it was measured on (0.75 steps/s and 30 s
# per validation; more beside other work); trainer.max_steps=2500 fits 60 minutes there and gave 58.1 % AP,
# 0.44 x, 0.049 / 0.038.
defaults:
  - override /data: simbench
trainer:
  max_steps: 3000
  val_check_interval: 500
  limit_val_batches: 1.0   # the whole validation split (117 samples, about 30 s)
checkpoint_every_n_steps: 100
evaluation:
  log_images: 0            # as measured: no dashboard images at the validations
