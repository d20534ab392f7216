name: late
channels: 16
feature_layers: 2
