# The reproduction study's benchmark at paper size, for a GPU (`lfplatform ablate --study simbench-full`):
# the simulated HDL-64E (64 x 2048, ATG4D-like), 400 / 50 / 100 scenes of 160 sweeps (as `simbench`, so that
# >= 80 % of samples have the 3 s target).
defaults:
  - sim_hdl64e
  - _self_
source:
  seed: 2026
  num_scenes: {train: 400, val: 50, test: 100}
  sim: {num_sweeps: 160}
