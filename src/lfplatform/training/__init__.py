"""Training: the LaserFlow LightningModule, its optimiser schedule and the CLI commands that run it."""
