"""lfplatform's Hydra configs, shipped inside the package (see setup.py)."""
