name: multiclass
hidden_channels: 64
prior_probability: 0.01
initial_dims: [4.5, 1.9]
initial_scale: 1.0
rotation_init: azimuth   # azimuth: boxes start along the ray | zero: headings start free (docs/results.md)
