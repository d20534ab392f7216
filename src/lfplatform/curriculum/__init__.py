"""Uncertainty curricula (registry CURRICULUM) and the alpha-annealing callback (paper Section III-C)."""

from lfplatform.curriculum.callback import AlphaAnnealing
from lfplatform.curriculum.curricula import (
    Curriculum,
    CurriculumError,
    NoCurriculum,
    UncertaintyCurriculum,
    WeightCurriculum,
    build_curriculum,
)

__all__ = [
    "AlphaAnnealing",
    "Curriculum",
    "CurriculumError",
    "NoCurriculum",
    "UncertaintyCurriculum",
    "WeightCurriculum",
    "build_curriculum",
]
