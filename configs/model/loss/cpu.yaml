# The CPU recipe's objective (the default; docs/results.md, "Training recipe"): the paper's terms with four changes
# and one extra term so that a short CPU budget trains both heads, the forecasts and well-placed boxes:
# - the focal loss is divided by the foreground pixel count (RetinaNet) instead of all pixels, and lambda = 1:
#   at initialisation the paper's weighting gives the classifier 1/300 of the regression's gradient on the
#   shared layers, and the classifier then barely learns in a few thousand steps;
# - objects with fewer than 20 points get proportionally less regression weight (1 / max(n, 20) per pixel)
#   instead of counting as much as a dense object: nearly empty objects held 44 % of the regression weight.
# - mean_gradient: equalised: every forecast step's motion is pushed as hard as the t = 0 box (the KL's mean
#   gradient is 1/b, and b grows to metres at 3 s while the forecast is poor, so with the plain KL the forecasts
#   stayed at zero motion through a 900-step run); same loss value, same scale gradients, the t = 0 box untouched.
# - box_gradient: disentangled: centre, heading and dims each trained on their own corners with the other parts at
#   the ground truth (same loss value): the joint corner loss kept the boxes 0.3-0.6 m short while the heading was
#   uncertain; AP at 0.7 IoU was higher in each of three paired runs (docs/results.md, "The 450-step fit").
# - heading_weight: 1.0: an L1 term on the t = 0 rotation output (losses/heading.py; not in the paper): the corner
#   loss turns side-on cars' headings both ways and the pushes cancel; the term pulls them straight at the truth.
#   Higher AP on each of two seeds of the 450-step fit and at 500 / 1,000 steps of data=simbench ("The heading").
# The paper's values: model/loss=paper.
lambda_reg: 1.0
gamma: 2.0
uncertainty: true    # false: the paper's "No Uncertainty" row (mean only, L1 on the corners)
cls_normalizer: foreground
object_weight: capped
object_weight_cap: 20
mean_gradient: equalised   # kl (the paper's) | equalised
box_gradient: disentangled # joint (the paper's) | disentangled (docs/results.md, "The 450-step fit")
heading_weight: 1.0      # L1 on the t = 0 rotation output (losses/heading.py); 0: off, as in the paper
centre_gradient_weight: 1.0  # disentangled only: the centres' gradient times this (same loss value)
motion_state_weight: 0.0     # BCE on the head's moving logit (losses/motion_state.py; needs head.motion_state=true)
motion_state_threshold: 1.0  # metres from the t = 0 centre within the horizon that make an object moving
