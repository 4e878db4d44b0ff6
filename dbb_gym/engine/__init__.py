"""The engine every face is a thin adapter of.

| module | what |
|---|---|
| :mod:`~dbb_gym.engine.plant` | ``TransportCore``: sheet, measured box, obstacles, robots; u in |
| :mod:`~dbb_gym.engine.config` | ``TaskConfig``: the faces' shared arguments, validated once |
| :mod:`~dbb_gym.engine.layout` | ``ObservationLayout``: named slices of the observations |
| :mod:`~dbb_gym.engine.snapshot` | ``StepSnapshot``: per-state quantities computed once |
| :mod:`~dbb_gym.engine.task` | ``TaskBatch``: B tasks, actions, rewards, episodes, ``info`` |
| :mod:`~dbb_gym.engine.shield` | ``Shield``: the CBF-QP on what is applied; ``ShieldConfig`` |
"""

from dbb_gym.engine.config import RewardWeights, TaskConfig
from dbb_gym.engine.layout import ObservationLayout
from dbb_gym.engine.plant import TransportCore
from dbb_gym.engine.shield import Shield, ShieldConfig
from dbb_gym.engine.snapshot import StepSnapshot
from dbb_gym.engine.task import TaskBatch

__all__ = ["ObservationLayout", "RewardWeights", "Shield", "ShieldConfig", "StepSnapshot",
           "TaskBatch", "TaskConfig", "TransportCore"]
