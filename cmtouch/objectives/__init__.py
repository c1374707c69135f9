"""cmtouch.objectives: the seven cross-modal objectives (pure functions of latent tensors).

``get_objective(name)`` builds one; see ``registry`` for the accepted names.
"""

from cmtouch.objectives.base import LatentBatch, Objective
from cmtouch.objectives.registry import (
    LEARNING_RATES,
    OBJECTIVES,
    PAPER_NAMES,
    UnknownObjectiveError,
    canonical_name,
    config_problems,
    get_objective,
    learning_rate,
)

__all__ = [
    "LEARNING_RATES",
    "OBJECTIVES",
    "PAPER_NAMES",
    "LatentBatch",
    "Objective",
    "UnknownObjectiveError",
    "canonical_name",
    "config_problems",
    "get_objective",
    "learning_rate",
]
