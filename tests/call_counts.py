"""Count the engine's work per environment step (``python tests/call_counts.py``).

Calls of the obstacle motion, the sensing test, the target errors and eq. (9) are counted
by a profile hook (so import style does not matter) over shielded and plain steps of every
face; ``tests/test_engine.py`` bounds them.
"""

from __future__ import annotations

import sys
from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np

import dbb_gym
from dbb_gym.safety import CBFSafetyFilter

#: (file, function) -> the work it does. ``kernels.py`` are the compiled (numba) kernels,
#: seen when Python calls their dispatcher; the numpy references beside them in
#: ``dbb.py`` are watched too, so that neither path can hide a second evaluation.
WATCHED = {
    ("obstacles.py", "states"): "obstacle states",
    ("obstacles.py", "sensed_by_gripper"): "sensing test",
    ("nominal.py", "errors"): "target errors",
    ("dbb.py", "gripper_accelerations"): "eq. (9)",
    ("dbb.py", "gripper_map"): "eq. (9)",
    ("kernels.py", "gripper_accelerations"): "eq. (9)",
    ("kernels.py", "gripper_map"): "eq. (9)",
}


def _watched(code: Any) -> str | None:
    return WATCHED.get((code.co_filename.rsplit("/", 1)[-1], code.co_name))


def count(step: Any, steps: int = 5) -> dict[str, float]:
    """Calls of the watched functions over ``steps`` calls of ``step()``, as calls per step
    (a fraction where the work is not the same every step)."""
    counts: Counter[str] = Counter()

    def hook(frame: Any, event: str, arg: Any) -> None:
        name = None
        if event == "call":
            name = _watched(frame.f_code)
        elif event == "c_call" and hasattr(arg, "py_func"):  # a numba dispatcher
            name = _watched(arg.py_func.__code__)
        if name is not None:
            counts[name] += 1

    sys.setprofile(hook)
    try:
        for _ in range(steps):
            step()
    finally:
        sys.setprofile(None)
    return {k: v / steps for k, v in counts.items()}  # type: ignore[return-value]


def faces() -> dict[str, Any]:
    """One step function per face and mode, after a reset."""
    out: dict[str, Any] = {}
    for mode in ("dbb", "grippers"):
        for shielded in (False, True):
            env: Any = gym.make(dbb_gym.ENV_ID, scenario="static", action_mode=mode)
            if shielded:
                env = CBFSafetyFilter(env, timing=False)
            env.reset(seed=0)
            action = np.zeros(env.action_space.shape, np.float32)
            out[f"gymnasium {mode}{' + shield' if shielded else ''}"] = \
                (lambda e=env, a=action: e.step(a))
    for shielded in (False, True):
        penv = dbb_gym.parallel_env(scenario="static", shield=shielded, shield_timing=False)
        penv.reset(seed=0)
        zero = {a: np.zeros(2, np.float32) for a in penv.agents}
        out[f"pettingzoo{' + shield' if shielded else ''}"] = (lambda e=penv, a=zero: e.step(a))
    return out


def table() -> dict[str, dict[str, float]]:
    """Calls per step for every face."""
    return {name: count(step) for name, step in faces().items()}


if __name__ == "__main__":
    names = list(dict.fromkeys(WATCHED.values()))
    print("| face | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for face, counts in table().items():
        print(f"| {face} | " + " | ".join(f"{counts.get(n, 0):g}" for n in names) + " |")
