# The paper's objective (Section III-C): focal loss averaged over all (valid) pixels, lambda = 4, gamma = 2,
# every object's regression averaged over its pixels (each object counts once). Select with model/loss=paper.
lambda_reg: 4.0
gamma: 2.0
uncertainty: true    # false: the paper's "No Uncertainty" row (mean only, L1 on the corners)
cls_normalizer: valid
object_weight: object
object_weight_cap: 20
mean_gradient: kl          # the KL as it stands (the means' gradient is 1/b times a factor)
box_gradient: joint        # the corner loss as it stands
heading_weight: 0.0      # no such term in the paper
centre_gradient_weight: 1.0  # disentangled only: the centres' gradient times this (same loss value)
motion_state_weight: 0.0     # no such term in the paper
motion_state_threshold: 1.0  # metres from the t = 0 centre within the horizon that make an object moving
