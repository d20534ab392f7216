name: late
channels: 16
feature_layers: 2
range_change: false   # true: add each previous sweep's signed range change (not in the paper, docs/results.md)
