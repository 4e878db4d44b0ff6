"""Every core: the batched compiled kernels give the same results on 1 thread and on 2."""

from __future__ import annotations

import numpy as np
import pytest

import dbb_gym
from dbb_gym.sim import kernels

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="needs numba")


@pytest.fixture
def threads():
    """Set the thread count inside a test; restored after."""
    before = dbb_gym.get_num_threads()
    yield dbb_gym.set_num_threads
    dbb_gym.set_num_threads(before)


def shielded_rollout(mode: str, steps: int = 25) -> list[np.ndarray]:
    """A shielded vector rollout of 6 random tasks (traps among them), seeded."""
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        6, scenario=RandomScenarioGenerator(difficulty=1.0, traps=0.5), action_mode=mode,
        max_episode_steps=12), timing=False)
    obs, _ = venv.reset(seed=4)
    rng = np.random.default_rng(4)
    out = [obs]
    for _ in range(steps):
        obs, reward, _, _, info = venv.step(
            rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32))
        out += [obs, reward, info["applied_action"], info["cbf"]["correction"],
                info["cbf"]["certified"], info["min_clearance"]]
    return out


@pytest.mark.skipif(kernels._thread_limit() < 2, reason="numba was started with one thread")
@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_one_thread_and_two_give_the_same_rollout(threads, mode):
    threads(1)
    serial = shielded_rollout(mode)
    assert dbb_gym.get_num_threads() == 1
    threads(2)
    parallel = shielded_rollout(mode)
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_thread_count_is_validated_and_capped(threads, monkeypatch):
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(ValueError, match="count"):
            threads(bad)
    assert threads(10_000) == kernels._thread_limit()
    monkeypatch.setenv(kernels.THREADS_VARIABLE, "1")
    assert threads() == 1 == dbb_gym.get_num_threads()
    monkeypatch.setenv(kernels.THREADS_VARIABLE, "many")
    with pytest.raises(ValueError, match=kernels.THREADS_VARIABLE):
        threads()
    monkeypatch.delenv(kernels.THREADS_VARIABLE)
    assert threads() == min(kernels.available_cores(), kernels._thread_limit())
