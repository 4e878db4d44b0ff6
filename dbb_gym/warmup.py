"""Compile the numba kernels into numba's on-disk cache before the first run needs them.

A fresh install has an empty cache: the first plain step compiles the physics and
measurement kernels (~10 s on a 2-core AMD EPYC), the first shielded step the filter's
(~15-25 s more), the first batch of at least :data:`~dbb_gym.sim.kernels.PARALLEL_MIN_ENVS`
environments their parallel builds. ``dbb-gym warmup`` (run by ``make setup``) takes one
step of each face in :data:`FACES`, the faces in separate processes at once (numba
compiles on one thread, so two faces on two cores take the time of the longer), and
every later process loads the kernels from the cache (under a second).

numba keys its cache to the source files and the CPU: after an upgrade of dbb_gym or on
another machine the kernels compile again (once). A process that builds the first task
with an empty cache says so in one line on stderr
(:func:`~dbb_gym.sim.kernels.announce_first_compile`), so a first run is not silent.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from dbb_gym import _validation as check


def _shielded_env() -> None:
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.safety import CBFSafetyFilter

    for mode in ("dbb", "grippers"):
        env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static", action_mode=mode))
        env.reset(seed=0)
        env.step(env.action_space.sample())


def _vector_env() -> None:
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.safety import CBFSafetyVectorFilter
    from dbb_gym.sim.kernels import PARALLEL_MIN_ENVS

    env = CBFSafetyVectorFilter(gym.make_vec(dbb_gym.ENV_ID, num_envs=PARALLEL_MIN_ENVS,
                                             vectorization_mode="vector_entry_point",
                                             scenario="random"))
    env.reset(seed=0)
    env.step(env.action_space.sample())


def _pettingzoo() -> None:
    from dbb_gym import marl
    from dbb_gym.safety import DecentralisedCBFSafetyFilter, ParallelCBFSafetyFilter

    for shield in (ParallelCBFSafetyFilter, DecentralisedCBFSafetyFilter):
        env = shield(marl.parallel_env(scenario="static"))
        env.reset(seed=0)
        env.step({agent: env.action_space(agent).sample() for agent in env.agents})


#: What ``dbb-gym warmup`` compiles: one step of each face, by name.
FACES: dict[str, Callable[[], None]] = {
    "env": _shielded_env,  # shielded: the plain kernels on the way, then the filter's
    "vector": _vector_env,  # the parallel builds
    "pettingzoo": _pettingzoo,  # the per-gripper shield's QP
}


def warmup(faces: tuple[str, ...] = tuple(FACES), jobs: int | None = None,
           report: Callable[[str], None] | None = print) -> list[dict[str, Any]]:
    """Step each face once in its own process, ``jobs`` at a time; returns their times.

    Args:
        faces: names in :data:`FACES`.
        jobs: processes at once (default: the cores this process may use).
        report: called with one line per face as it ends (``None``: silent).

    Returns:
        ``[{"face": name, "seconds": wall time}, ...]`` in the order the faces ended.

    Raises:
        RuntimeError: a face's process failed (its stderr's tail in the message).
    """
    for face in faces:
        check.one_of("faces", face, tuple(FACES))
    from dbb_gym.sim.kernels import available_cores

    jobs = available_cores() if jobs is None else check.integer_at_least("jobs", jobs, 1)
    waiting, done = list(faces), []
    running: dict[str, tuple[float, subprocess.Popen[str]]] = {}
    while waiting or running:
        while waiting and len(running) < jobs:
            face = waiting.pop(0)
            running[face] = (time.perf_counter(), subprocess.Popen(
                [sys.executable, "-m", "dbb_gym.warmup", face], stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE, text=True, env=os.environ.copy()))
        for face, (start, proc) in list(running.items()):
            if proc.poll() is None:
                continue
            _, err = proc.communicate()
            del running[face]
            if proc.returncode != 0:
                for _, other in running.values():
                    other.kill()
                raise RuntimeError(f"warmup of {face!r} failed:\n{err[-2000:]}")
            done.append({"face": face, "seconds": time.perf_counter() - start})
            if report is not None:
                report(f"compiled {face} in {done[-1]['seconds']:.1f} s")
        time.sleep(0.05)
    return done


if __name__ == "__main__":  # one face, in the process warmup() started
    FACES[sys.argv[1]]()
