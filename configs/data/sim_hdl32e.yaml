# Simulated nuScenes-like data: HDL-32E, 32 x 1024, 20 Hz (paper size; GPU). The nuScenes-like experiment
# turns augmentation on, as the paper does on nuScenes.
sensor: hdl32e
num_sweeps: 5
future_steps: 6
future_interval: 0.5
map_channels: true
min_points: 1
batch_size: 8
num_workers: 8
cache_scenes: 8
cache_sweeps: 64
augment: {enabled: false, translation_std: [1.0, 1.0, 0.2], rotation_deg: 180.0, scale_range: [0.95, 1.05]}
source:
  name: simulator
  seed: 0
  workers: 8
  cache_dir: ${oc.env:LFPLATFORM_CACHE,${oc.env:HOME}/.cache/lfplatform}
  num_scenes: {train: 400, val: 50, test: 50}
  sim: {num_sweeps: 200}   # 10 s at 20 Hz: 3 s of future after 4 sweeps of history
