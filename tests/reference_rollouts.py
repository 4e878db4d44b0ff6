"""Reference rollouts of every face, to pin behaviour across refactors and machines.

``python tests/reference_rollouts.py`` records them into
``tests/data/reference_rollouts.pkl.gz``; ``tests/test_reference_rollouts.py`` checks them.
Each rollout feeds fixed, seeded actions (not a policy's) for a few dozen steps with short
episodes, so autoresets are exercised; the shields run with ``timing=False``.

A rollout is a list of *events* (a reset or a step with its action). For every event the
file keeps the face's whole state before it (the pickled environment and wrapper stack:
envs pickle) and the numeric leaves of what the event returned. That lets the test restore
any recorded state and redo one event, which compares the code's arithmetic with the
recording's without the closed loop's chaos in between.
"""

from __future__ import annotations

import dataclasses
import lzma
import pickle
import platform
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import dbb_gym
from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter

PATH = Path(__file__).parent / "data" / "reference_rollouts.pkl.xz"
STEPS = 40
EPISODE = 15  # steps per episode, so that every rollout resets twice
STATE_EVERY = 4  # the file keeps the state before every reset and every 4th event
# recorded before the "episode" default of time_feature
KWARGS: dict[str, Any] = {"scenario": "random", "num_obstacles": 3, "time_feature": "scenario"}

Outputs = dict[str, np.ndarray]


def flatten(prefix: str, value: Any, out: dict[str, np.ndarray]) -> None:
    """Numeric leaves of (nested) results, keyed by path, as float64 arrays."""
    if isinstance(value, dict):
        for key in sorted(value):
            if key in ("solve_time", "terminal_observation"):  # wall clock; a copy of obs
                continue
            flatten(f"{prefix}/{key}", value[key], out)
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            flatten(f"{prefix}/{i}", item, out)
        return
    arr = np.asarray(value)
    if arr.dtype.kind in "biuf":
        out[prefix] = arr.astype(np.float64)


@dataclass
class Event:
    """One call on a face: ``reset`` (with its seed) or ``step`` (with its action)."""

    kind: str
    seed: int | None = None
    action: Any = None  # (dim,) or (B, dim) float32; a dict per agent when applied


def _actions(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    # Within [-1, 1] mostly, with some values outside to exercise the clip.
    return rng.uniform(-1.2, 1.2, size=shape).astype(np.float32)


class _Recorder:
    """Applies events and remembers the last outputs (the event streams read them)."""

    def __init__(self, apply: Callable[[Any, Event], Outputs]) -> None:
        self.apply_fn = apply
        self.last: Outputs = {}

    def __call__(self, env: Any, event: Event) -> Outputs:
        self.last = self.apply_fn(env, event)
        return self.last


# ---------------------------------------------------------------- the faces
# Each face: a builder (the environment before its first reset), how one event is applied,
# and the events of its rollout (drawn as the rollout runs: a reset follows an episode end).

def build_single(mode: str, shielded: bool) -> Any:
    env: Any = gym.make(dbb_gym.ENV_ID, action_mode=mode, max_episode_steps=EPISODE, **KWARGS)
    return CBFSafetyFilter(env, timing=False) if shielded else env


def apply_single(env: Any, event: Event) -> Outputs:
    out: Outputs = {}
    if event.kind == "reset":
        obs, info = env.reset(seed=event.seed)
        flatten("obs", obs, out)
        flatten("reset_info", info, out)
    else:
        names = ("obs", "reward", "terminated", "truncated", "info")
        for name, value in zip(names, env.step(event.action), strict=True):
            flatten(name, value, out)
    return out


def events_single(env: Any, apply: _Recorder) -> Iterator[Event]:
    rng = np.random.default_rng(1)
    yield Event("reset", seed=3)
    for _ in range(STEPS):
        event = Event("step", action=_actions(rng, env.action_space.shape))
        yield event
        if apply.last["terminated"] or apply.last["truncated"]:
            yield Event("reset")


def build_vector(mode: str, shielded: bool) -> Any:
    env: Any = gym.make_vec(dbb_gym.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point",
                            action_mode=mode, max_episode_steps=EPISODE, flat_info=False,
                            **KWARGS)
    return CBFSafetyVectorFilter(env, timing=False) if shielded else env


def events_vector(env: Any, apply: _Recorder) -> Iterator[Event]:
    rng = np.random.default_rng(2)
    yield Event("reset", seed=5)
    for _ in range(STEPS):
        yield Event("step", action=_actions(rng, env.action_space.shape))


def build_parallel(shielded: bool) -> Any:
    return dbb_gym.parallel_env(shield=shielded, shield_timing=False, max_cycles=EPISODE,
                                flat_info=False, **KWARGS)


def apply_parallel(env: Any, event: Event) -> Outputs:
    if event.kind == "step":  # one row of the joint action per agent
        joint = {a: event.action[i] for i, a in enumerate(env.agents)}
        event = dataclasses.replace(event, action=joint)
    out = apply_single(env, event)  # the same results, per agent
    flatten("state", env.state(), out)
    out["done"] = np.float64(not env.agents)
    return out


def events_parallel(env: Any, apply: _Recorder) -> Iterator[Event]:
    rng = np.random.default_rng(3)
    yield Event("reset", seed=7)
    for _ in range(STEPS):
        if apply.last["done"]:
            yield Event("reset")
        yield Event("step", action=_actions(rng, (len(env.possible_agents), 2)))


def build_shared(shielded: bool) -> Any:
    return SharedParameterVecEnv(2, seed=9, shield=shielded, max_episode_steps=EPISODE,
                                 reward_weights={"progress": 5.0}, **KWARGS)


def apply_shared(env: Any, event: Event) -> Outputs:
    out: Outputs = {}
    if event.kind == "reset":
        flatten("obs", env.reset(), out)
    else:
        env.step_async(event.action)
        names = ("obs", "reward", "done", "info")
        for name, value in zip(names, env.step_wait(), strict=True):
            flatten(name, value, out)
    return out


def events_shared(env: Any, apply: _Recorder) -> Iterator[Event]:
    rng = np.random.default_rng(4)
    yield Event("reset")
    for _ in range(STEPS):
        yield Event("step", action=_actions(rng, (env.num_envs, 2)))


@dataclass(frozen=True)
class Face:
    """How to build one face, apply an event to it and draw its rollout's events."""

    build: Callable[[], Any]
    apply: Callable[[Any, Event], Outputs]
    events: Callable[[Any, _Recorder], Iterator[Event]]


def faces() -> dict[str, Face]:
    """Every face of the package, plain and shielded, by run name."""
    out: dict[str, Face] = {}
    for shielded in (False, True):
        tag = "shield" if shielded else "plain"
        for mode in ("dbb", "grippers"):
            out[f"single-{mode}-{tag}"] = Face(
                lambda m=mode, s=shielded: build_single(m, s), apply_single, events_single)
            out[f"vector-{mode}-{tag}"] = Face(
                lambda m=mode, s=shielded: build_vector(m, s), apply_single, events_vector)
        out[f"parallel-{tag}"] = Face(lambda s=shielded: build_parallel(s), apply_parallel,
                                      events_parallel)
        out[f"shared-{tag}"] = Face(lambda s=shielded: build_shared(s), apply_shared,
                                    events_shared)
    return out


def rollout(face: Face, keep_states: bool = False) -> list[dict[str, Any]]:
    """The face's rollout from a fresh build: per event, its outputs (and prior state)."""
    env = face.build()
    recorder = _Recorder(face.apply)
    records: list[dict[str, Any]] = []
    for i, event in enumerate(face.events(env, recorder)):
        kept = keep_states and (event.kind == "reset" or i % STATE_EVERY == 0)
        state = pickle.dumps(env, protocol=pickle.HIGHEST_PROTOCOL) if kept else None
        records.append({"event": dataclasses.asdict(event), "state": state,
                        "out": recorder(env, event)})
    return records


def redo(record: dict[str, Any], face: Face) -> Outputs:
    """Restore the recorded state and apply the recorded event once more."""
    env = pickle.loads(record["state"])
    return face.apply(env, Event(**record["event"]))


def difference(reference: Outputs, got: Outputs) -> tuple[float, str]:
    """The largest scaled difference between two events' outputs, and its key.

    Each array's difference is divided by ``max(1, max |reference|)``: relative for large
    values, absolute for the small ones (a reward term or a correction near 0). A key
    missing on either side, a shape change or a NaN on one side only is ``inf``.
    """
    worst, where = 0.0, ""
    for key in sorted(set(reference) | set(got)):
        if key not in reference or key not in got:
            return float("inf"), key
        a, b = reference[key], got[key]
        if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
            return float("inf"), key
        finite = ~np.isnan(a)
        if not finite.any():
            continue
        a, b = a[finite], b[finite]
        with np.errstate(invalid="ignore"):  # inf - inf, masked by the equality below
            gap = np.where(a == b, 0.0, np.abs(a - b))  # equal infinities: no gap
        err = float(np.max(gap)) / max(1.0, float(np.max(np.abs(a[np.isfinite(a)]),
                                                         initial=0.0)))
        if err > worst:
            worst, where = err, key
    return worst, where


def machine() -> dict[str, str]:
    """Where a reference was recorded (kept in the file, shown when a check fails)."""
    import numba

    return {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
            "numpy": np.__version__, "numba": numba.__version__}


def record_all() -> dict[str, Any]:
    """Every face's rollout with its states, and the machine that recorded it."""
    return {"machine": machine(),
            "runs": {name: rollout(face, keep_states=True) for name, face in faces().items()}}


def load() -> dict[str, Any]:
    """The recorded reference (``record_all``'s form)."""
    with lzma.open(PATH, "rb") as fh:
        return pickle.load(fh)  # the repository's own file


if __name__ == "__main__":
    data = record_all()
    PATH.parent.mkdir(parents=True, exist_ok=True)
    # xz: consecutive states share most of their bytes, which its large window finds.
    with lzma.open(PATH, "wb", preset=9 | lzma.PRESET_EXTREME) as fh:
        pickle.dump(data, fh, protocol=pickle.HIGHEST_PROTOCOL)
    events = sum(len(r) for r in data["runs"].values())
    print(f"wrote {events} events of {len(data['runs'])} rollouts to {PATH} "
          f"({PATH.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
