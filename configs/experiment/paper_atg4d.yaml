# @package _global_
# Paper-size run on the simulated 64-beam sensor (ATG4D-like), on a GPU:
#   lfplatform fit experiment=paper_atg4d fusion=proposed curriculum=uncertainty
defaults:
  - override /data: sim_hdl64e
  - override /model: paper
  - override /trainer: gpu
evaluation:
  roi: atg4d
fusion:
  range_change: false   # the paper's fusion (with a plugin fusion that has no such option, add ~fusion.range_change)
