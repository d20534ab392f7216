"""Multi-sweep fusion strategies (registry ``FUSION``): ``proposed``, ``late`` and ``early``.

Importing this package registers the builtin strategies. :class:`Fusion` and :class:`SweepFusion` are the
contract a plugin's fusion subclasses (see :mod:`lfplatform.model.fusion.base`).
"""

from lfplatform.model.fusion.base import Fusion, SweepFusion
from lfplatform.model.fusion.early import EarlyFusion
from lfplatform.model.fusion.proposed import LateFusion, ProposedFusion, SweepFeatureFusion, ego_motion_features

__all__ = ["EarlyFusion", "Fusion", "LateFusion", "ProposedFusion", "SweepFeatureFusion", "SweepFusion", "ego_motion_features"]
