# The FIRST reproduction study's benchmark (kept so that docs/results.md's first study stays reproducible;
# superseded by `simbench`) (`lfplatform ablate`, docs/results.md): simulated with a fixed seed,
# split by scene (every scene belongs to exactly one split). Sized so that the whole study (8 trained models x
# 2 seeds, each fit + test) runs on 2 CPU cores in at most 100 minutes: the HDL-32E beams at 256 columns
# (about 0.55 s per training step of 4 samples with model=small), 24 / 4 / 8 scenes of 50 sweeps.
# The first use simulates the scenes (about 1 minute on 2 cores) into cache_dir and reuses them afterwards.
defaults:
  - sim_small
  - _self_
sensor: small256
source:
  seed: 2026
  num_scenes: {train: 24, val: 4, test: 8}
  sim: {num_sweeps: 50}
