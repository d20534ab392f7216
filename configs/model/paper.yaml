# Paper-size network (Fig. 3: 64 kernels in the backbone) and LaserNet's optimiser set-up.
# The paper's objective too (model/loss=paper); model/loss=cpu gives the CPU recipe's.
defaults:
  - small
  - override loss: paper
  - _self_
backbone:
  channels: 64
  num_stages: 4
  blocks_per_stage: 2
optimizer:
  name: adam
  lr: 2.0e-3
  weight_decay: 0.0
scheduler:
  warmup_steps: 1000
  decay: exponential
  gamma: 0.99
  decay_every: 1500
postprocess:
  score: probability   # the paper's ranking: mean class probability (model=small: auto)
