# The same study at paper size, for a GPU: data=simbench-full (simulated HDL-64E), model=paper, trainer=gpu,
# 3 seeds. Its running time has not been measured (no GPU was available when it was written).
#   lfplatform ablate --study simbench-full --background
name: simbench-full
seeds: [0, 1, 2]
# Overrides of every run, fit and test. The network groups default to +fusion=proposed
# +curriculum=uncertainty +head=vehicle; each row changes only what its ablation changes.
common:
  - data=simbench-full
  - model=paper
  - fusion.range_change=false       # the paper's fusion: no range-change channels
  - trainer=gpu
  - trainer.max_steps=100000
  - trainer.val_check_interval=5000    # also the checkpoint interval, so a stopped run resumes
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
  - title: Ablation Study on Multi-Sweep Fusion (paper Table III)
    rows: [early_fusion, no_transformer, global_ego_motion, proposed, zero_motion]
    classes: [vehicle]
  - title: Ablation Study on the Training Procedure (paper Table IV)
    rows: [no_uncertainty, no_curriculum, weight_curriculum, proposed]
    classes: [vehicle]
  - title: Full Sensor Range Multi-Class Detection and Motion Forecasting (paper Table V)
    rows: [{proposed: Vehicle Only}, multiclass]
    classes: [vehicle, bicycle, pedestrian]
calibration: [proposed]
# The paper's claims, checked by the report: `better` has the lower L2 (or higher AP) than `worse`.
orderings:
  - {better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_transformer, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: global_ego_motion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_curriculum, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: weight_curriculum, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: AP/vehicle}
  - {better: proposed, worse: zero_motion, metric: vehicle/l2@3.0s}
