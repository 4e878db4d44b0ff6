"""Reference rollouts of every face, to pin behaviour across refactors.

``python tests/reference_rollouts.py`` records them into ``tests/data/reference_rollouts.npz``;
``tests/test_reference_rollouts.py`` replays them and requires bit-identical results. Each
rollout feeds fixed, seeded actions (not a policy's) for a few dozen steps with short
episodes, so autoresets are exercised; the shields run with ``timing=False``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import dbb_gym
from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter

PATH = Path(__file__).parent / "data" / "reference_rollouts.npz"
STEPS = 40
EPISODE = 15  # steps per episode, so that every rollout resets twice
# recorded before the "episode" default of time_feature
KWARGS: dict[str, Any] = {"scenario": "random", "num_obstacles": 3, "time_feature": "scenario"}


def _flatten(prefix: str, value: Any, out: dict[str, list[Any]]) -> None:
    """Numeric leaves of (nested) info dicts, keyed by path."""
    if isinstance(value, dict):
        for key in sorted(value):
            if key == "solve_time":  # wall clock (the shared VecEnv's shield has no switch)
                continue
            _flatten(f"{prefix}/{key}", value[key], out)
        return
    arr = np.asarray(value)
    if arr.dtype.kind in "biuf":
        out.setdefault(prefix, []).append(arr.astype(np.float64))


def _record_step(out: dict[str, list[Any]], obs: Any, reward: Any, terminated: Any,
                 truncated: Any, info: Any) -> None:
    """One step's results, flattened into ``out``."""
    for key, value in (("obs", obs), ("reward", reward), ("terminated", terminated),
                       ("truncated", truncated), ("info", info)):
        _flatten(key, value, out)


def _actions(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    # Within [-1, 1] mostly, with some values outside to exercise the clip.
    return rng.uniform(-1.2, 1.2, size=shape).astype(np.float32)


def single(mode: str, shielded: bool) -> dict[str, np.ndarray]:
    env: Any = gym.make(dbb_gym.ENV_ID, action_mode=mode, max_episode_steps=EPISODE, **KWARGS)
    if shielded:
        env = CBFSafetyFilter(env, timing=False)
    rng = np.random.default_rng(1)
    out: dict[str, list[Any]] = {}
    obs, info = env.reset(seed=3)
    _flatten("obs", obs, out)
    _flatten("reset_info", info, out)
    for _ in range(STEPS):
        obs, reward, term, trunc, info = env.step(_actions(rng, env.action_space.shape))
        _record_step(out, obs, reward, term, trunc, info)
        if term or trunc:
            obs, info = env.reset()
            _flatten("obs", obs, out)
    return {k: np.stack(v) for k, v in out.items()}


def vector(mode: str, shielded: bool) -> dict[str, np.ndarray]:
    env: Any = gym.make_vec(dbb_gym.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point",
                            action_mode=mode, max_episode_steps=EPISODE, **KWARGS)
    if shielded:
        env = CBFSafetyVectorFilter(env, timing=False)
    rng = np.random.default_rng(2)
    out: dict[str, list[Any]] = {}
    obs, info = env.reset(seed=5)
    _flatten("obs", obs, out)
    for _ in range(STEPS):
        obs, reward, term, trunc, info = env.step(_actions(rng, env.action_space.shape))
        _record_step(out, obs, reward, term, trunc, info)
    return {k: np.stack(v) for k, v in out.items()}


def parallel(shielded: bool) -> dict[str, np.ndarray]:
    env = dbb_gym.parallel_env(shield=shielded, shield_timing=False, max_cycles=EPISODE,
                               **KWARGS)
    rng = np.random.default_rng(3)
    out: dict[str, list[Any]] = {}
    obs, info = env.reset(seed=7)
    for _ in range(STEPS):
        if not env.agents:
            obs, info = env.reset()
        joint = _actions(rng, (len(env.agents), 2))
        obs, rewards, terms, truncs, infos = env.step(
            {a: joint[i] for i, a in enumerate(env.agents)})
        _record_step(out, obs, rewards, terms, truncs, infos)
        _flatten("state", env.state(), out)
    return {k: np.stack(v) for k, v in out.items()}


def shared(shielded: bool) -> dict[str, np.ndarray]:
    env = SharedParameterVecEnv(2, seed=9, shield=shielded, max_episode_steps=EPISODE,
                                reward_weights={"progress": 5.0}, **KWARGS)
    rng = np.random.default_rng(4)
    out: dict[str, list[Any]] = {}
    _flatten("obs", env.reset(), out)
    for _ in range(STEPS):
        env.step_async(_actions(rng, (env.num_envs, 2)))
        obs, reward, done, infos = env.step_wait()
        for key, value in (("obs", obs), ("reward", reward), ("done", done)):
            _flatten(key, value, out)
        for i, info in enumerate(infos):
            info = {k: v for k, v in info.items() if k != "terminal_observation"}
            _flatten(f"info{i}", info, out)
    return {k: np.stack(v) for k, v in out.items()}


def record_all() -> dict[str, np.ndarray]:
    """Every face's rollout, flattened into one dict of arrays."""
    runs: dict[str, dict[str, np.ndarray]] = {}
    for shielded in (False, True):
        tag = "shield" if shielded else "plain"
        for mode in ("dbb", "grippers"):
            runs[f"single-{mode}-{tag}"] = single(mode, shielded)
            runs[f"vector-{mode}-{tag}"] = vector(mode, shielded)
        runs[f"parallel-{tag}"] = parallel(shielded)
        runs[f"shared-{tag}"] = shared(shielded)
    return {f"{run}:{key}": value for run, data in runs.items() for key, value in data.items()}


if __name__ == "__main__":
    data = record_all()
    PATH.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(PATH, **data)
    print(f"wrote {len(data)} arrays to {PATH}", file=sys.stderr)
