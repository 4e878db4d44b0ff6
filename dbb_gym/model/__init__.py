"""The deformable bounding box: extraction from points, the DBB model, identification."""

from dbb_gym.model.bbox import YAW_METHODS, BoundingBox, BoundingBoxTracker, DBBState
from dbb_gym.model.dbb import DBBModel, check_proposition_1, gripper_accelerations

__all__ = [
    "YAW_METHODS",
    "BoundingBox",
    "BoundingBoxTracker",
    "DBBModel",
    "DBBState",
    "check_proposition_1",
    "gripper_accelerations",
]
