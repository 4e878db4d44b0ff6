"""Old home of the plant; it lives in :mod:`dbb_gym.engine.plant` now (names kept here)."""

from dbb_gym.engine.plant import TransportCore, grasp_rates, shape_projector

__all__ = ["TransportCore", "grasp_rates", "shape_projector"]
