# Simulated data for CPU training (the default): the 32-beam table at 512 columns, 10 Hz.
# First use simulates the scenes into cache_dir (about 1.5 minutes on 2 cores, about 0.5 GB) and reuses them afterwards.
sensor: small            # SensorSpec preset name, or a dict of SensorSpec fields
num_sweeps: 5            # input sweeps per sample, current included
future_steps: 6          # forecast steps T
future_interval: 0.5     # seconds between forecast steps
map_channels: true       # height-above-ground and on-road input channels
min_points: 1            # objects with fewer points in the current sweep are not targets
batch_size: 4
num_workers: 2
cache_scenes: 24         # decoded scenes kept per worker (all of train: no re-decoding)
cache_sweeps: 64         # per-sweep range images kept per worker (un-augmented samples)
shuffle_block_scenes: 0  # > 0: training shuffles within blocks of this many scenes (keeps the scene cache warm)
val_sample_stride: 1     # validation keeps every n-th sample of each scene (a cheaper learning curve)
test_sample_stride: 1    # the same for the test split
augment: {enabled: false, translation_std: [1.0, 1.0, 0.2], rotation_deg: 180.0, scale_range: [0.95, 1.05]}
source:
  name: simulator
  seed: 0
  workers: 2
  cache_dir: ${oc.env:LFPLATFORM_CACHE,${oc.env:HOME}/.cache/lfplatform}
  num_scenes: {train: 24, val: 4, test: 4}
  sim: {num_sweeps: 50}
