# @package _global_
# Paper-size run on the simulated 32-beam, 20 Hz sensor (nuScenes-like) with augmentation, on a GPU.
defaults:
  - override /data: sim_hdl32e
  - override /model: paper
  - override /trainer: gpu
data:
  augment:
    enabled: true
evaluation:
  roi: nuscenes
  forecast_recall: {vehicle: 0.6, pedestrian: 0.6, bicycle: 0.6}
fusion:
  range_change: false   # the paper's fusion (with a plugin fusion that has no such option, add ~fusion.range_change)
