"""Hydra config groups contributed by this plugin (found through the ``lfplatform.configs`` entry point)."""
