"""dbb_gym.rllib's parts that need no Ray: the env creator and the clear errors without it."""

import importlib.util

import numpy as np
import pytest

from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.rllib import ENV, PARALLEL_ENV, env_creator, own_policy, shared_policy
from dbb_gym.safety import CBFSafetyFilter

HAS_RAY = importlib.util.find_spec("ray") is not None


def test_the_env_creator_builds_the_task_and_the_shield():
    env = env_creator({"scenario": "random", "difficulty": 0.2, "shield": True,
                       "control_dt": 0.1, "max_episode_steps": 7})
    assert isinstance(env, CBFSafetyFilter)
    task = env.unwrapped.task
    assert isinstance(task.generator, RandomScenarioGenerator)
    assert task.generator.difficulty == 0.2 and task.core.dt == pytest.approx(0.1)
    obs, _ = env.reset(seed=3)
    for _ in range(7):
        obs, _, terminated, truncated, info = env.step(np.zeros(5, np.float32))
    assert truncated and "cbf" in info
    plain = env_creator({"scenario": "static"})
    assert not isinstance(plain, CBFSafetyFilter)


def test_the_env_creator_refuses_what_cannot_work():
    with pytest.raises(ValueError, match="shield"):
        env_creator({"scenario": "static", "deadlock": True})
    with pytest.raises(TypeError, match="unknown task argument"):
        env_creator({"scenario": "static", "colour": "red"})


def test_policy_mapping_and_names():
    assert shared_policy("gripper_3") == "shared"
    assert own_policy("gripper_3") == "gripper_3"
    assert ENV != PARALLEL_ENV


@pytest.mark.skipif(HAS_RAY, reason="checks the message shown without the rllib extra")
def test_without_ray_the_extra_is_named():
    from dbb_gym import rllib

    for call in (rllib.register, rllib.violation_counter,
                 lambda: rllib.RLlibPolicy("nowhere"), lambda: rllib.restore("nowhere")):
        with pytest.raises(ImportError, match=r"dbb-gym\[rllib\]"):
            call()
