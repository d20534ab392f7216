"""From per-pixel network outputs to objects: clustering, NMS (the trajectory coding they use is
:mod:`lfplatform.geometry.trajectories`, shared with the loss)."""
