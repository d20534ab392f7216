name: vehicle
hidden_channels: 64
prior_probability: 0.01
initial_dims: [4.5, 1.9]
initial_scale: 1.0
initial_offset: 0.0     # metres the t = 0 centre offset starts at along each point's ray (0: centres on the points)
motion_scale: 1.0       # metres of each forecast step's displacement per unit of the network's output
rotation_init: azimuth   # azimuth: boxes start along the ray | zero: headings start free (docs/results.md)
motion_branch: shared   # shared: forecasts from the box's regression branch (the paper) | separate: their own branch
motion_state: false     # true: one more output, the logit that the pixel's object moves (model.loss.motion_state_weight)
