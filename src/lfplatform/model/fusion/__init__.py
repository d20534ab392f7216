"""Multi-sweep fusion strategies (registry ``FUSION``): ``proposed``, ``late`` and ``early``.

Importing this package registers the builtin strategies.
"""

from lfplatform.model.fusion.base import Fusion
from lfplatform.model.fusion.early import EarlyFusion
from lfplatform.model.fusion.proposed import LateFusion, ProposedFusion, SweepFeatureFusion, ego_motion_features

__all__ = ["EarlyFusion", "Fusion", "LateFusion", "ProposedFusion", "SweepFeatureFusion", "ego_motion_features"]
