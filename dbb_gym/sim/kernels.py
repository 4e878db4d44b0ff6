"""The sheet's control period as one compiled kernel (numba), environment by environment.

:func:`advance` runs every substep of :meth:`dbb_gym.sim.sheet.SheetSim.step` for B
environments whose state is stored contiguously per environment, with no Python loop and
no temporaries larger than a group of :data:`LANE_WIDTH` sheets (its inner loops run over
the group's environments: SIMD). It performs the same floating-point operations in
the same order as the numpy reference path (``SheetSim(backend="numpy")``): the spring
forces are gathered through the incidence matrix's CSR rows exactly as scipy's sparse
product does, so both paths give bit-identical states (``tests/test_sheet.py``).

numba is optional at run time: without it (or with ``DBB_GYM_PHYSICS=numpy``) the sheet
uses the numpy path. Compiled code is cached on disk (``cache=True``): a process pays the
compilation (a few seconds, reported by ``dbb-gym bench``) once per installation.

**Every core.** The batched kernels (this one, the filter's and the gatekeeper's) run their
environments in parallel (numba ``parallel=True``, ``prange`` over B): the environments
are independent and each writes only its own rows, so the result does not depend on the
thread count (``tests/test_threads.py``). :func:`set_num_threads` sets the count (default:
the cores this process may run on, or ``DBB_GYM_NUM_THREADS``); a process pool of
environments (SB3's ``SubprocVecEnv``, ``--jobs``) should give each worker one. The
threading layer is a fork-safe one (``NUMBA_THREADING_LAYER=forksafe`` unless set: TBB if
installed, else numba's workqueue, which must not be entered from two Python threads at
once).
"""

from __future__ import annotations

import functools
import importlib.util
import os
import sys
import types
from collections.abc import Callable
from typing import Any

import numpy as np

#: numba is installed: the compiled kernels (physics, filter) can run.
AVAILABLE = importlib.util.find_spec("numba") is not None
#: ``SheetSim(backend="auto")`` uses the kernel unless ``DBB_GYM_PHYSICS=numpy``.
PHYSICS_COMPILED = AVAILABLE and os.environ.get("DBB_GYM_PHYSICS", "").lower() != "numpy"


def _not_compiled(*args: Any, **kwargs: Any) -> Any:
    """Stand-in for numba's decorator: without numba the kernel is never called."""
    return lambda func: func


if AVAILABLE:
    import numba
    from numba import config as _numba_config
    from numba import njit, prange

    if "NUMBA_THREADING_LAYER" not in os.environ:
        # A fork-safe layer (TBB, else numba's workqueue): process pools fork after the
        # parent stepped environments, and GNU OpenMP aborts a forked child.
        setattr(_numba_config, "THREADING_LAYER", "forksafe")  # noqa: B010 (untyped module)
else:
    njit = _not_compiled
    prange = range  # type: ignore[misc]

#: Environment variable with the default thread count of the compiled kernels.
THREADS_VARIABLE = "DBB_GYM_NUM_THREADS"


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _thread_limit() -> int:
    """The most threads numba was started with (``NUMBA_NUM_THREADS``)."""
    return int(getattr(_numba_config, "NUMBA_NUM_THREADS"))  # noqa: B009 (untyped module)


def set_num_threads(count: int | None = None) -> int:
    """Threads for the batched compiled kernels; returns the count set.

    ``None``: ``DBB_GYM_NUM_THREADS`` if set, else :func:`available_cores`. The count is
    capped at numba's own limit (``NUMBA_NUM_THREADS``, fixed when numba starts). Without
    numba there is one thread.
    """
    if not AVAILABLE:
        return 1
    if count is None:
        given = os.environ.get(THREADS_VARIABLE)
        if given is None:
            count = available_cores()
        else:
            try:
                count = int(given)
            except ValueError:
                raise ValueError(f"{THREADS_VARIABLE} must be a whole number >= 1, got "
                                 f"{given!r}") from None
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a whole number >= 1 (threads), got {count!r}")
    count = min(int(count), _thread_limit())
    numba.set_num_threads(count)
    return count


if AVAILABLE and (THREADS_VARIABLE in os.environ or available_cores() < _thread_limit()):
    set_num_threads()  # numba's own default is every CPU of the machine, not the process's


def get_num_threads() -> int:
    """The threads the batched compiled kernels run on now (1 without numba)."""
    if not AVAILABLE:
        return 1
    return int(numba.get_num_threads())


#: Least batch a :func:`batched` kernel runs its parallel build on: below it starting the
#: threads costs more than they save (measured by ``dbb-gym bench``, rows "cores").
PARALLEL_MIN_ENVS = 16

#: Environments per SIMD group in the parallel build of :func:`advance`: its inner loops run
#: over this many environments at once, which the compiler vectorises (at 8 it did not).
LANE_WIDTH = 16


class BatchedKernel:
    """A kernel over B independent environments, compiled serial and parallel.

    Called, it runs the parallel build on at least :data:`PARALLEL_MIN_ENVS` environments
    (B: the first argument's first axis) when more than one thread is set or the kernel
    has SIMD lanes (``lanes > 1``: that build is also the vectorised one), else the serial
    one. Both are the same function (``prange`` is ``range`` in the serial build; a kernel
    that reads the global ``LANES`` sees 1 in the serial build and ``lanes`` in the
    parallel one) and give the same results. Each compiles on its first use.
    """

    def __init__(self, func: Callable[..., Any], lanes: int = 1) -> None:
        self.lanes = lanes
        self._func = func
        functools.update_wrapper(self, func)

    def _build(self, suffix: str, lanes: int, **options: Any) -> Any:
        func = self._func
        # Compile-time constants for the build (numba freezes globals); read when first
        # called, once the kernel's module has defined every helper the kernel uses.
        scope = {**func.__globals__, "LANES": lanes}
        # Each build has its own name: numba's on-disk cache keys by the function's name
        # and bytecode, not by its compile options or globals.
        twin = types.FunctionType(func.__code__, scope, func.__name__ + suffix,
                                  func.__defaults__, func.__closure__)
        twin.__qualname__ = func.__qualname__ + suffix
        twin.__module__ = func.__module__
        return njit(cache=True, error_model="numpy", **options)(twin)

    @functools.cached_property
    def serial(self) -> Any:
        """The build that runs one environment after another on the calling thread."""
        return self._build("", 1)

    @functools.cached_property
    def parallel(self) -> Any:
        """The build that runs the environments on every thread (``prange``)."""
        return self._build("_parallel", self.lanes, parallel=True)

    def __call__(self, *args: Any) -> Any:
        """Run the serial or the parallel build on ``args`` (the class docstring)."""
        if args[0].shape[0] >= PARALLEL_MIN_ENVS and (self.lanes > 1 or get_num_threads() > 1):
            return self.parallel(*args)
        return self.serial(*args)


def batched(func: Callable[..., Any] | None = None, *, lanes: int = 1) -> Any:
    """Compile ``func`` (whose loop over environments is a ``prange``) serial and parallel.

    ``@batched`` or ``@batched(lanes=k)`` (the parallel build sees ``LANES = k``).
    """
    if func is None:
        return functools.partial(BatchedKernel, lanes=lanes)
    return BatchedKernel(func, lanes)


LANES = 1  # what a lane kernel reads outside its builds (its own builds bind their own)


@batched(lanes=LANE_WIDTH)
def advance(x, v, gp, gv, grasp_force, acc, first, second, rest_length, stiffness,
            damping, indptr, indices, signs, grasp, h, num_substeps, mass, gravity,
            air_drag, gripper_height, floor, max_speed, bad, order):
    """Advance B sheets by their ``num_substeps`` semi-implicit Euler substeps, in place.

    ``bad (B,)`` is set where, at the end, a node is faster than ``max_speed`` or not
    finite (the numpy path's divergence test).

    The environments go in groups of ``LANES`` (1 in the serial build, :data:`LANE_WIDTH`
    in the parallel one), taken in ``order`` (the environments sorted by substep count,
    so that a group's counts are close): a group's state is copied into arrays whose last
    axis is the environment, every inner loop runs over it (SIMD), and an environment
    whose count is reached is held by masks while the others of its group go on. Each
    environment still gets exactly the operations of the numpy path, in the same order.

    Shapes: x, v ``(B, n, 3)``; gp, gv, acc ``(B, N, 2)``; grasp_force ``(B, N, 3)``;
    first, second, rest_length ``(S,)``; stiffness, damping ``(B, S)``; indptr, indices,
    signs: the ``(n, S)`` incidence matrix in CSR form; grasp ``(B, N)`` grasped node
    indices; h, mass ``(B,)`` substep (s) and nodal mass (kg); num_substeps, order ``(B,)``.
    """
    lanes = LANES
    num_envs, n = x.shape[0], x.shape[1]
    s_count, g_count = first.shape[0], grasp.shape[1]
    for group in prange((num_envs + lanes - 1) // lanes):  # independent groups
        used = min(lanes, num_envs - group * lanes)
        env = np.empty(lanes, np.int64)  # a short last group repeats its last environment
        count = np.zeros(lanes, np.int64)  # ... with no substeps
        xg, vg = np.empty((n, 3, lanes)), np.empty((n, 3, lanes))
        kg, cg = np.empty((s_count, lanes)), np.empty((s_count, lanes))
        hg, inv_mass, weight = np.empty(lanes), np.empty(lanes), np.empty(lanes)
        pos, vel, accel = (np.empty((g_count, 2, lanes)), np.empty((g_count, 2, lanes)),
                           np.empty((g_count, 2, lanes)))
        held_force, node_of = np.empty((g_count, 3, lanes)), np.empty((g_count, lanes), np.int64)
        pull, force = np.empty((s_count, 3, lanes)), np.empty((n, 3, lanes))
        most = 0
        for w in range(lanes):
            e = order[group * lanes + min(w, used - 1)]
            env[w] = e
            if w < used:
                count[w] = num_substeps[e]
                most = max(most, count[w])
            hg[w], inv_mass[w], weight[w] = h[e], h[e] / mass[e], mass[e] * gravity
            for node in range(n):
                for c in range(3):
                    xg[node, c, w], vg[node, c, w] = x[e, node, c], v[e, node, c]
            for s in range(s_count):
                kg[s, w], cg[s, w] = stiffness[e, s], damping[e, s]
            for g in range(g_count):
                node_of[g, w] = grasp[e, g]
                for c in range(2):
                    pos[g, c, w], vel[g, c, w], accel[g, c, w] = gp[e, g, c], gv[e, g, c], \
                        acc[e, g, c]
                for c in range(3):
                    held_force[g, c, w] = grasp_force[e, g, c]
        for k in range(most):
            for s in range(s_count):
                i, j, rest = first[s], second[s], rest_length[s]
                for w in range(lanes):
                    dx = xg[j, 0, w] - xg[i, 0, w]
                    dy = xg[j, 1, w] - xg[i, 1, w]
                    dz = xg[j, 2, w] - xg[i, 2, w]
                    length = np.sqrt(dx * dx + dy * dy + dz * dz)
                    scale = length if length > 1e-12 else 1e-12
                    ux, uy, uz = dx / scale, dy / scale, dz / scale
                    rel = ((vg[j, 0, w] - vg[i, 0, w]) * ux + (vg[j, 1, w] - vg[i, 1, w]) * uy
                           + (vg[j, 2, w] - vg[i, 2, w]) * uz)
                    tension = kg[s, w] * (length - rest)
                    tension = tension + cg[s, w] * rel
                    pull[s, 0, w] = tension * ux
                    pull[s, 1, w] = tension * uy
                    pull[s, 2, w] = tension * uz
            for node in range(n):  # the incidence product, row by row as scipy does it
                for c in range(3):
                    for w in range(lanes):
                        force[node, c, w] = 0.0
                for q in range(indptr[node], indptr[node + 1]):
                    sign, s = signs[q], indices[q]
                    for c in range(3):
                        for w in range(lanes):
                            force[node, c, w] += sign * pull[s, c, w]
                for w in range(lanes):
                    force[node, 2, w] = force[node, 2, w] - weight[w]
                if air_drag > 0.0:
                    for c in range(3):
                        for w in range(lanes):
                            force[node, c, w] -= air_drag * vg[node, c, w]
            for node in range(n):
                for c in range(3):
                    for w in range(lanes):
                        if k < count[w]:
                            vg[node, c, w] += inv_mass[w] * force[node, c, w]
                            xg[node, c, w] += hg[w] * vg[node, c, w]
            for w in range(lanes):
                if k < count[w]:
                    for g in range(g_count):
                        node = node_of[g, w]
                        for c in range(3):
                            held_force[g, c, w] = -force[node, c, w]
                        for c in range(2):
                            pos[g, c, w] += hg[w] * vel[g, c, w] \
                                + 0.5 * hg[w] * hg[w] * accel[g, c, w]
                            vel[g, c, w] += hg[w] * accel[g, c, w]
                            xg[node, c, w], vg[node, c, w] = pos[g, c, w], vel[g, c, w]
                        xg[node, 2, w], vg[node, 2, w] = gripper_height, 0.0
            if floor:
                for node in range(n):
                    for w in range(lanes):
                        if xg[node, 2, w] < 0.0 and k < count[w]:
                            xg[node, 2, w] = 0.0
                            if vg[node, 2, w] < 0.0:
                                vg[node, 2, w] = 0.0
        limit = max_speed * max_speed
        for w in range(used):
            e = env[w]
            for node in range(n):
                for c in range(3):
                    x[e, node, c], v[e, node, c] = xg[node, c, w], vg[node, c, w]
            for g in range(g_count):
                for c in range(2):
                    gp[e, g, c], gv[e, g, c] = pos[g, c, w], vel[g, c, w]
                for c in range(3):
                    grasp_force[e, g, c] = held_force[g, c, w]
            bad[e] = False
            for node in range(n):
                speed2 = vg[node, 0, w] * vg[node, 0, w] + vg[node, 1, w] * vg[node, 1, w] \
                    + vg[node, 2, w] * vg[node, 2, w]
                if not speed2 <= limit:  # faster, inf or NaN
                    bad[e] = True


#: The line :func:`announce_first_compile` prints.
FIRST_COMPILE_NOTE = (
    "dbb_gym: compiling the simulator's kernels (numba) into the on-disk cache, once per "
    "installation and CPU: the first step takes ~10 s, the first shielded step 15-30 s "
    "more (on 2 cores). `dbb-gym warmup` compiles them ahead.")
_announced = False


def announce_first_compile() -> bool:
    """Print :data:`FIRST_COMPILE_NOTE` to stderr if the cache lacks the physics kernel.

    At most once per process (later calls return False); called when a task is built.
    Returns whether it printed. Reads numba's index file of the physics kernel: a cache
    made on another CPU is not detected (its kernels compile again, unannounced).
    """
    global _announced
    if _announced:
        return False
    _announced = True
    if not PHYSICS_COMPILED:
        return False
    try:
        index = advance.serial._cache._cache_file._index_path  # numba's FunctionCache
    except AttributeError:  # another numba layout: say nothing rather than guess
        return False
    if os.path.exists(index):
        return False
    print(FIRST_COMPILE_NOTE, file=sys.stderr, flush=True)
    return True
