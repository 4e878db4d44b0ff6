"""Old home of the task batch; it lives in :mod:`dbb_gym.engine` now (names kept here)."""

from dbb_gym.engine.config import ACTION_MODES, RewardWeights
from dbb_gym.engine.layout import BOX_FEATURES, OBS_LIMIT, OBSTACLE_FEATURES
from dbb_gym.engine.shield import (
    DEFORMATION_ENVELOPE,
    DIMS_BARRIER_RATE,
    MODEL_ERROR_MARGIN,
    RECOVERY_RATE,
)
from dbb_gym.engine.task import (
    SCENARIO_NAMES,
    TaskBatch,
    identified_model,
    resolve_scenario,
    select,
)

__all__ = ["ACTION_MODES", "BOX_FEATURES", "DEFORMATION_ENVELOPE", "DIMS_BARRIER_RATE",
           "MODEL_ERROR_MARGIN", "OBSTACLE_FEATURES", "OBS_LIMIT", "RECOVERY_RATE",
           "SCENARIO_NAMES", "RewardWeights", "TaskBatch", "identified_model",
           "resolve_scenario", "select"]
