"""Gymnasium environments of the transport task."""

from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.envs.transport_env import DeformableTransportEnv

__all__ = ["DeformableTransportEnv", "RandomScenarioGenerator"]
