# The paper's ablations (Tables III and IV), its multi-class table (Table V) and calibration figure on the CPU
# benchmark data=simbench (version 2), with the CPU recipe (model/loss=cpu, mean_gradient=equalised): 8 trained
# models x 3 seeds.
# Per-row budget: 450 steps of batch 4, read off the proposed model's validation curve (docs/results.md,
# "Forecasts: the means' gradient"): by step 450 its moving-vehicle L2 at 3 s has separated from zero motion
# (0.77 x the reference), and 450 steps is what 24 runs fit into about 9 hours of 2 quiet cores (about 2.5 s per
# step, one validation, the test split: about 23 minutes per run). The curve has not plateaued there (AP and
# the forecast still improve at step 900), so the study compares the rows early in training; a longer budget
# needs a faster machine (data=simbench-full is the GPU study).
# Measured 2026-12-16 with the joint box gradient (seed 0, 2 cores shared with one or two other trainings): fit
# 12.4-20.6 minutes, test 2.0-2.8 minutes per row; those runs were set aside when the recipe switched to the
# disentangled box gradient (docs/results.md, "The 450-step fit"), and the study restarted with it.
#   lfplatform ablate --background            (resumable: rerun the same command to continue)
name: simbench
seeds: [0, 1, 2]
# Overrides of every run, fit and test. The network groups default to +fusion=proposed
# +curriculum=uncertainty +head=vehicle; each row changes only what its ablation changes.
common:
  - data=simbench
  - model=small
  - trainer=cpu
  - trainer.max_steps=450
  - trainer.val_check_interval=450
  - checkpoint_every_n_steps=150       # last.ckpt, so a stopped run resumes
  - trainer.limit_val_batches=1.0
  - logger=tensorboard
  - evaluation.log_images=0
rows:
  proposed: {label: Proposed Method}
  early_fusion: {label: Early Fusion, overrides: [+fusion=early]}
  no_transformer: {label: No Transformer Network, overrides: [+fusion=late]}
  global_ego_motion: {label: Global Ego-Motion Feature, overrides: [fusion.ego_motion_frame=global]}
  no_uncertainty: {label: No Uncertainty, overrides: [model.loss.uncertainty=false]}
  no_curriculum: {label: No Learning Curriculum, overrides: [+curriculum=none]}
  weight_curriculum: {label: Weight-based Curriculum, overrides: [+curriculum=weight]}
  multiclass: {label: Multi-Class, overrides: [+head=multiclass]}
  zero_motion:
    label: Zero-Motion Forecast (reference)
    evaluate: proposed                 # no training: the proposed model's checkpoint, t = 0 boxes held still
    overrides: [evaluation.forecast=zero_motion]
tables:
  - title: Ablation Study on Multi-Sweep Fusion (paper Table III), LEVEL_1 vehicles
    rows: [early_fusion, no_transformer, global_ego_motion, proposed, zero_motion]
    classes: [vehicle]
  - title: Ablation Study on the Training Procedure (paper Table IV), LEVEL_1 vehicles
    rows: [no_uncertainty, no_curriculum, weight_curriculum, proposed]
    classes: [vehicle]
  - title: Full Sensor Range Multi-Class Detection and Motion Forecasting (paper Table V), LEVEL_1
    rows: [{proposed: Vehicle Only}, multiclass]
    classes: [vehicle, bicycle, pedestrian]
calibration: [proposed]
# The paper's claims, checked by the report per seed: `better` has the lower L2 (or higher AP) than `worse`.
# Unprefixed metrics are the headline level (LEVEL_1); LEVEL_2/... the same on every vehicle with a point.
orderings:
  - {better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_transformer, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: global_ego_motion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_curriculum, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: weight_curriculum, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: AP/vehicle}
  - {better: proposed, worse: zero_motion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: zero_motion, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: no_curriculum, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: early_fusion, metric: LEVEL_2/vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: LEVEL_2/AP/vehicle}
