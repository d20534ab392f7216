name: proposed
channels: 16
feature_layers: 2
transformer_layers: 2
ego_motion_frame: local
