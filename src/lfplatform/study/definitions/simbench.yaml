# The paper's ablations (Tables III and IV), its multi-class table (Table V) and calibration figure on the CPU
# benchmark data=simbench (version 2), with the default recipe of `lfplatform fit` (model=small: 5 backbone stages,
# the CPU loss with its heading term, the fusions' range change): 9 trained models (the paper's 8 and No Range
# Change) x 3 seeds.
# Per-row budget: 600 steps of batch 4, read off the proposed model's validation curve with this recipe
# (docs/results.md, "The third study's budget", seed 0, 2026-12-25): the moving-vehicle L2 at 3 s is 0.73 / 0.66 x
# the zero-motion reference at steps 300 / 600 (7.7 of the true 15.4 m predicted), so at 600 the rows' forecasts
# have separated from holding boxes still; the paper's fusion at 600 steps was still at 0.91 x, which is why the
# previous study (simbench-2026-12-17) ran an older recipe. AP at 0.7 IoU is 21 % at step 600, far from this
# recipe's plateau (57 % by 2,500 steps without the range change): the rows are compared well before convergence;
# a longer budget needs a faster machine (data=simbench-full is the GPU study).
# Cost on the 2-core AMD EPYC of 2026-12-25: two runs side by side (one thread each) take 16-25 minutes of fit and
# 2-4 of test per run (seed 0): 27 runs in about 5-6 hours with --jobs 2.
#   lfplatform ablate --background --jobs 2   (resumable: rerun the same command to continue)
name: simbench
seeds: [0, 1, 2]
# Overrides of every run, fit and test. The network groups default to +fusion=proposed
# +curriculum=uncertainty +head=vehicle; each row changes only what its ablation changes.
common:
  - data=simbench
  - model=small
  - trainer=cpu
  - trainer.max_steps=600
  - trainer.val_check_interval=600
  - checkpoint_every_n_steps=150       # last.ckpt, so a stopped run resumes
  - trainer.limit_val_batches=1.0
  - logger=tensorboard
  - evaluation.log_images=0
rows:
  proposed: {label: Proposed Method}
  # not one of the paper's rows: the range change (ours, the default since 2026-12-25) taken out again, so that the
  # study measures it paired by seed; this row is the paper's proposed fusion
  no_range_change: {label: No Range Change, overrides: [fusion.range_change=false]}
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
  proposed_probability:
    # No Uncertainty has no scales to rank by, so it ranks by class probability (score: auto); this row ranks the
    # proposed model's detections the same way, so that the two rows' AP differ only by what the training did.
    label: Proposed Method, ranked by probability
    evaluate: proposed
    overrides: [model.postprocess.score=probability]
tables:
  - title: Ablation Study on Multi-Sweep Fusion (paper Table III), LEVEL_1 vehicles
    rows: [early_fusion, no_transformer, global_ego_motion, no_range_change, proposed, zero_motion]
    classes: [vehicle]
  - title: Ablation Study on the Training Procedure (paper Table IV), LEVEL_1 vehicles
    rows: [no_uncertainty, no_curriculum, weight_curriculum, proposed, proposed_probability]
    classes: [vehicle]
  - title: Full Sensor Range Multi-Class Detection and Motion Forecasting (paper Table V), LEVEL_1
    rows: [{proposed: Vehicle Only}, multiclass]
    classes: [vehicle, bicycle, pedestrian]
calibration: [proposed]
# The paper's claims, checked by the report per seed and on each difficulty level (LEVEL_1: more than 5 points in
# the box, LEVEL_2: at least 1): `better` has the lower L2 (or higher AP) than `worse`. A metric may name one
# level (LEVEL_2/AP/vehicle) to be checked on that level only.
orderings:
  - {better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_transformer, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: global_ego_motion, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_curriculum, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: weight_curriculum, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: vehicle/l2@3.0s}
  - {better: proposed, worse: no_uncertainty, metric: AP/vehicle}
  - {better: proposed_probability, worse: no_uncertainty, metric: AP/vehicle}
  - {better: proposed, worse: zero_motion, metric: vehicle/l2@3.0s}
# Every L2 claim again on the moving vehicles (ground truth moves >= 1 m over the horizon), where forecasting
# shows; the all-vehicle L2 is mostly parked cars and compares each row's own matched detections.
  - {better: proposed, worse: zero_motion, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: no_transformer, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: global_ego_motion, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: no_curriculum, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: weight_curriculum, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: no_uncertainty, metric: vehicle/l2@3.0s/moving}
# ... and as a fraction of holding each row's own matched boxes still (rows match different vehicles).
  - {better: proposed, worse: early_fusion, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
  - {better: proposed, worse: no_transformer, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
  - {better: proposed, worse: global_ego_motion, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
  - {better: proposed, worse: no_curriculum, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
  - {better: proposed, worse: weight_curriculum, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
  - {better: proposed, worse: no_uncertainty, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
# The range change against the paper's fusion (not a claim of the paper: what the default adds to it).
  - {better: proposed, worse: no_range_change, metric: vehicle/l2@3.0s/moving}
  - {better: proposed, worse: no_range_change, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
  - {better: proposed, worse: no_range_change, metric: AP/vehicle}
