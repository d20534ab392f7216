name: early
channels: 16
layers: 2
range_change: true    # each previous sweep's signed range change at the current pixels; false: the paper's fusion (docs/results.md)
