# CPU-sized network: trains on the simulated `small` sensor within minutes on 2 cores.
# The objective is the group model/loss: cpu (the CPU recipe, default) or paper (the paper's normalisation).
# num_stages: 5 column halvings (stride 32, so sensor widths must be multiples of 32; 352 K parameters, about the
# step time of 3): a pixel sees the whole of a near car. With the heading term, 2,000 steps of data=simbench gave
# test AP 52.0 % at 0.7 IoU against 42.4 % with 3 stages and no heading term (docs/results.md, "Five backbone
# stages"). The current study (`lfplatform ablate`, simbench) runs it; the two earlier studies pinned 3.
defaults:
  - loss: cpu
  - _self_
backbone:
  channels: 32
  num_stages: 5
  blocks_per_stage: 1
optimizer:
  name: adamw          # adamw | adam (LaserNet's set-up: Adam with warm-up and exponential decay)
  lr: 2.0e-3
  weight_decay: 1.0e-4
scheduler:
  warmup_steps: 30
  decay: cosine        # cosine | exponential | constant
  min_lr_ratio: 0.05   # cosine: final lr / lr
  gamma: 0.99          # exponential: lr factor per decay_every steps
  decay_every: 100
postprocess:
  score_threshold: 0.1
  bandwidth: 1.0
  nms_iou: 0.3
  max_objects: 200
  # Ranking of the objects (NMS, AP, the forecast's recall point): probability = mean class probability (the
  # paper's); localised = times the predicted probability that the t = 0 corners lie within
  # localisation_tolerance metres along and across track; auto = localised when the loss trains the
  # uncertainty (model.loss.uncertainty=true), else probability. docs/results.md, "Ranking by the uncertainty".
  score: auto
  localisation_tolerance: 0.2
  # With head.motion_state=true: objects whose mean moving probability is below this keep their t = 0 box over
  # the horizon (0: off, every object's forecast as regressed).
  motion_gate: 0.0
