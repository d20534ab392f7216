# The CPU benchmark (`lfplatform ablate`, docs/results.md), version 2: designed from data statistics
# (docs/results.md, "Benchmark design"; `python -m lfplatform.study.statistics data=simbench` prints them).
# - Sensor: the HDL-64E beams at 384 columns, 10 Hz, 70 m (`hdl64e384`): the median LEVEL_1 vehicle (> 5 points
#   at t = 0) has >= 30 points, at 1.5x the pixels of `sim_small`.
# - Scenes of 160 sweeps (16 s): with 5 input sweeps and a 3 s horizon, 81 % of samples have the full 3 s target.
# - 64 training scenes (9,984 samples, more than the training budget's samples), split by scene; val 6, test 12.
# - Validation scores every 8th sample of each scene and test every 4th (0.4 s apart), so that a learning-curve
#   point costs about a minute and a study row's test a few.
# - Training draws samples from blocks of 4 scenes at a time (shuffle_block_scenes), so that each loader
#   worker decodes a scene once per block instead of once per sample.
# The first use simulates the scenes into cache_dir (6.5 GB; 21 minutes on 2 cores shared with other work).
# The first study's benchmark is `simbench-v1`.
defaults:
  - sim_small
  - _self_
sensor: hdl64e384
cache_scenes: 4
shuffle_block_scenes: 4
val_sample_stride: 8     # validation: 117 samples spread over all 6 scenes
test_sample_stride: 4    # test: 468 of the 1,872 samples, from all 12 scenes
source:
  seed: 2027
  num_scenes: {train: 64, val: 6, test: 12}
  sim: {num_sweeps: 160}
