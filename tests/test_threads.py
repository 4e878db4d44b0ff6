"""Every core: the batched compiled kernels give the same results on 1 thread and on 2."""

from __future__ import annotations

import numpy as np
import pytest

import dbb_gym
from dbb_gym.cbf import compiled_filter
from dbb_gym.sim import kernels

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="needs numba")


@pytest.fixture
def threads():
    """Set the thread count inside a test; restored after."""
    before = dbb_gym.get_num_threads()
    yield dbb_gym.set_num_threads
    dbb_gym.set_num_threads(before)


def shielded_rollout(mode: str, steps: int = 25) -> list[np.ndarray]:
    """A shielded vector rollout of 16 random tasks (traps among them), seeded: enough
    for the parallel builds (``PARALLEL_MIN_ENVS``)."""
    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    assert 16 >= kernels.PARALLEL_MIN_ENVS
    venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        16, scenario=RandomScenarioGenerator(difficulty=1.0, traps=0.5), action_mode=mode,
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


def test_the_serial_build_runs_small_batches_and_the_parallel_one_large(threads, monkeypatch):
    calls = []
    kernel = kernels.advance
    monkeypatch.setattr(kernel, "serial", lambda *a: calls.append("serial"))
    monkeypatch.setattr(kernel, "parallel", lambda *a: calls.append("parallel"))
    small, large = np.zeros((kernels.PARALLEL_MIN_ENVS - 1, 1)), \
        np.zeros((kernels.PARALLEL_MIN_ENVS, 1))
    threads(1)  # on one thread too: the parallel build of the physics is the SIMD one
    kernel(small)
    kernel(large)
    assert calls == ["serial", "parallel"]
    calls.clear()
    kernel = compiled_filter.filter_batch  # no lanes: serial on one thread
    monkeypatch.setattr(kernel, "serial", lambda *a: calls.append("serial"))
    monkeypatch.setattr(kernel, "parallel", lambda *a: calls.append("parallel"))
    kernel(large)
    if kernels._thread_limit() >= 2:
        threads(2)
        kernel(small)
        kernel(large)
        assert calls == ["serial", "serial", "parallel"]
    else:
        assert calls == ["serial"]


def test_a_lane_kernel_sees_its_lane_count_in_each_build():
    def width(out):
        for i in kernels.prange(out.shape[0]):
            out[i] = LANES  # noqa: F821 (bound by each build)

    kernel = kernels.batched(lanes=5)(width)
    small, large = np.zeros(kernels.PARALLEL_MIN_ENVS - 1), np.zeros(kernels.PARALLEL_MIN_ENVS)
    kernel(small)
    kernel(large)
    assert set(small) == {1.0} and set(large) == {5.0}
    assert kernels.advance.lanes == kernels.LANE_WIDTH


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


def test_the_bench_measures_every_core_and_needs_vmas_for_its_anchors():
    import importlib.util

    from dbb_gym.bench import anchor_rates, core_scaling, run_benchmarks

    rows = core_scaling(batch_sizes=(kernels.PARALLEL_MIN_ENVS,), steps=3, repeats=1)
    counts = sorted({1, kernels.available_cores()})
    assert [r["threads"] for r in rows] == [t for t in counts for _ in range(3)]
    assert all(r["env_steps_per_s"] > 0 for r in rows)
    assert all("speed_up" in r for r in rows if r["threads"] > 1)
    if importlib.util.find_spec("vmas") is None:
        for call in (lambda: anchor_rates(), lambda: run_benchmarks(only=(), anchors=True)):
            with pytest.raises(ImportError, match=r"dbb-gym\[anchors\]"):
                call()
    else:
        rows = anchor_rates(batch_sizes=(kernels.PARALLEL_MIN_ENVS,), steps=3, repeats=1)
        assert "VMAS" in rows[0]["benchmark"] and all("vs_vmas" in r for r in rows[1:])
