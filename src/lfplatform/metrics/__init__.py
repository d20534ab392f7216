"""Evaluation metrics of the paper's Section IV as torchmetrics Metrics that are exact under DDP.

- :class:`BEVAveragePrecision`: rotated-BEV AP per class.
- :class:`ForecastL2AtRecall`: centre L2 error at fixed detection recall.
- :class:`TrajectoryCalibration`: along/cross-track calibration of the predicted Laplace distributions.
- :class:`CentreOffsetSlope`: whether the pixels know where on their object they lie (slope of the predicted on
  the true t = 0 centre offsets).
- :class:`RegionOfInterest`: evaluation regions (ATG4D 144 x 80 m, nuScenes 100 x 100 m, full 240 m circle).
- :mod:`lfplatform.metrics.results_table`: every results table (:func:`paper_table`, :class:`ResultsTable`) and
  :func:`results_to_json`.
"""

from lfplatform.metrics.ap import BEVAveragePrecision, average_precision
from lfplatform.metrics.calibration import TrajectoryCalibration, laplace_cdf
from lfplatform.metrics.centre_offsets import CentreOffsetSlope, pixel_centre_offsets
from lfplatform.metrics.forecast import DEFAULT_RECALLS, ForecastL2AtRecall, l2_at_recall
from lfplatform.metrics.matching import DEFAULT_IOU_THRESHOLDS, MetricInputError, greedy_match
from lfplatform.metrics.results_table import ResultsTable, paper_table, results_table, results_to_json
from lfplatform.metrics.roi import RegionOfInterest, RegionOfInterestError

__all__ = [
    "BEVAveragePrecision",
    "CentreOffsetSlope",
    "DEFAULT_IOU_THRESHOLDS",
    "DEFAULT_RECALLS",
    "ForecastL2AtRecall",
    "MetricInputError",
    "RegionOfInterest",
    "RegionOfInterestError",
    "ResultsTable",
    "TrajectoryCalibration",
    "average_precision",
    "greedy_match",
    "l2_at_recall",
    "laplace_cdf",
    "paper_table",
    "pixel_centre_offsets",
    "results_table",
    "results_to_json",
]
