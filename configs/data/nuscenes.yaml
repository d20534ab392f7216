# @package _global_
# nuScenes through nuscenes-devkit (pip install 'lfplatform[nuscenes]'): LIDAR_TOP, HDL-32E, 32 x 1024, 20 Hz.
#   lfplatform fit data=nuscenes data.root=/path/to/nuscenes data.version=v1.0-trainval \
#     fusion=proposed curriculum=uncertainty
# Selecting this data config also sets the paper's nuScenes evaluation protocol (100 x 100 m RoI, forecasts at
# 60 % recall and 0.5 IoU). Samples sit on the 2 Hz keyframes (the only labelled sweeps); see docs/data.md.
data:
  root: ???                # folder holding v1.0-*/ (tables), samples/ and sweeps/
  version: v1.0-trainval   # or v1.0-mini; v1.0-test (unlabelled) for predict with source.require_labels=false
  sensor: hdl32e
  num_sweeps: 5            # the current keyframe and the 4 LIDAR_TOP sweeps before it (0.2 s at 20 Hz)
  future_steps: 6          # 3 s of forecasts, one per following keyframe
  future_interval: 0.5
  map_channels: false      # no height-above-ground / on-road point fields from this source
  min_points: 1
  batch_size: 8
  num_workers: 8
  cache_scenes: 2          # a decoded scene is about 400 sweeps (~300 MB): keep few per worker
  cache_sweeps: 64
  augment: {enabled: true, translation_std: [1.0, 1.0, 0.2], rotation_deg: 180.0, scale_range: [0.95, 1.05]}
  source:
    name: nuscenes
    root: ${data.root}
    version: ${data.version}
    require_labels: true
    category_mapping: devkit  # or paper (emergency vehicles, strollers, wheelchairs counted); docs/data.md
evaluation:
  roi: nuscenes
  forecast_recall: {vehicle: 0.6, pedestrian: 0.6, bicycle: 0.6}
  forecast_iou: 0.5
