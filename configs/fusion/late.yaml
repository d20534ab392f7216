name: late
channels: 16
feature_layers: 2
range_change: true    # each previous sweep's signed range change at the current pixels; false: the paper's fusion (docs/results.md)
