name: early
channels: 16
layers: 2
