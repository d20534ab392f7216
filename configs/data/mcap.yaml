# Your own MCAP logs, one file per scene (foxglove.PointCloud or ROS 2 PointCloud2 + transforms; see
# lfplatform.data.mcap). Set the root: lfplatform fit data=mcap data.source.root=/path/to/logs
sensor: hdl32e           # used for logs without lfplatform.sensor metadata (the metadata wins)
num_sweeps: 5
future_steps: 6
future_interval: 0.5
map_channels: false      # true only when every sweep has height_above_ground and on_road point fields
min_points: 1
batch_size: 4
num_workers: 2
cache_scenes: 8
cache_sweeps: 64
augment: {enabled: false, translation_std: [1.0, 1.0, 0.2], rotation_deg: 180.0, scale_range: [0.95, 1.05]}
source:
  name: mcap
  root: ???
  splits: {train: "train/*.mcap", val: "val/*.mcap", test: "test/*.mcap"}
  topics: null           # or {lidar: /points, poses: /tf, annotations: /annotations}
  require_labels: false  # true: refuse unlabelled logs up front
