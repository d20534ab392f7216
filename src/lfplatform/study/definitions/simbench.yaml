# The paper's ablations (Tables III and IV), its multi-class table (Table V) and calibration figure on the CPU
# benchmark data=simbench (version 2), with the CPU recipe (model/loss=cpu): 8 trained models x 3 seeds.
# Per-row budget: 900 steps of batch 4, the length of the recipe's first learning-curve run (docs/results.md,
# "Training recipe"); that run had not plateaued, so revise it from a longer curve before trusting the study.
# Estimated (not yet measured on a quiet machine): about 20 minutes per row, about 8 hours for 24 rows.
#   lfplatform ablate --background            (resumable: rerun the same command to continue)
name: simbench
seeds: [0, 1, 2]
# Overrides of every run, fit and test. The network groups default to +fusion=proposed
# +curriculum=uncertainty +head=vehicle; each row changes only what its ablation changes.
common:
  - data=simbench
  - model=small
  - trainer=cpu
  - trainer.max_steps=900
  - trainer.val_check_interval=225     # also the checkpoint interval, so a stopped run resumes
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
