name: proposed
channels: 16
feature_layers: 2
transformer_layers: 2
ego_motion_frame: local
range_change: false   # true: add each previous sweep's signed range change (not in the paper, docs/results.md)
