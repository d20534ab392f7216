# The reproduction study's benchmark at paper size, for a GPU (`lfplatform ablate --study simbench-full`):
# the simulated HDL-64E (64 x 2048, ATG4D-like), same seed and protocol as `simbench`, 400 / 50 / 100 scenes.
defaults:
  - sim_hdl64e
  - _self_
source:
  seed: 2026
  num_scenes: {train: 400, val: 50, test: 100}
