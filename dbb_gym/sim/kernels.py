"""The sheet's control period as one compiled kernel (numba), environment by environment.

:func:`advance` runs every substep of :meth:`dbb_gym.sim.sheet.SheetSim.step` for B
environments whose state is stored contiguously per environment, with no Python loop and
no temporaries larger than one sheet. It performs the same floating-point operations in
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


#: Least batch a :func:`batched` kernel runs in parallel: below it starting the threads
#: costs more than they save (measured by ``dbb-gym bench``, rows "cores").
PARALLEL_MIN_ENVS = 16


class BatchedKernel:
    """A kernel over B independent environments, compiled serial and parallel.

    Called, it runs the parallel build on at least :data:`PARALLEL_MIN_ENVS` environments
    (B: the first argument's first axis) when more than one thread is set, else the serial
    one: both are the same function (``prange`` is ``range`` in the serial build), so they
    give the same results. Each compiles on its first use.
    """

    def __init__(self, func: Callable[..., Any]) -> None:
        self.serial = njit(cache=True)(func)
        # A twin of another name: numba's on-disk cache keys by the function's name and
        # bytecode, not by its compile options, so the two builds need two names.
        twin = types.FunctionType(func.__code__, func.__globals__, func.__name__ + "_parallel",
                                  func.__defaults__, func.__closure__)
        twin.__qualname__ = func.__qualname__ + "_parallel"
        twin.__module__ = func.__module__
        self.parallel = njit(cache=True, parallel=True)(twin)
        functools.update_wrapper(self, func)

    def __call__(self, *args: Any) -> Any:
        """Run the serial or the parallel build on ``args`` (the class docstring)."""
        if args[0].shape[0] >= PARALLEL_MIN_ENVS and get_num_threads() > 1:
            return self.parallel(*args)
        return self.serial(*args)


def batched(func: Callable[..., Any]) -> BatchedKernel:
    """Compile ``func`` (whose loop over environments is a ``prange``) serial and parallel."""
    return BatchedKernel(func)


@batched
def advance(x, v, gp, gv, grasp_force, acc, first, second, rest_length, stiffness,
            damping, indptr, indices, signs, grasp, h, num_substeps, mass, gravity,
            air_drag, gripper_height, floor, max_speed, bad):
    """Advance B sheets by their ``num_substeps`` semi-implicit Euler substeps, in place.

    ``bad (B,)`` is set where, at the end, a node is faster than ``max_speed`` or not
    finite (the numpy path's divergence test).

    Shapes: x, v ``(B, n, 3)``; gp, gv, acc ``(B, N, 2)``; grasp_force ``(B, N, 3)``;
    first, second, rest_length ``(S,)``; stiffness, damping ``(B, S)``; indptr, indices,
    signs: the ``(n, S)`` incidence matrix in CSR form; grasp ``(B, N)`` grasped node
    indices; h, mass ``(B,)`` substep (s) and nodal mass (kg); num_substeps ``(B,)``.
    """
    num_envs, n = x.shape[0], x.shape[1]
    s_count = first.shape[0]
    for b in prange(num_envs):  # independent environments: any thread count, same result
        pull = np.empty((s_count, 3))
        force = np.empty((n, 3))
        xb, vb, kb, cb, hb = x[b], v[b], stiffness[b], damping[b], h[b]
        step_gp = 0.5 * hb * hb
        inv_mass = hb / mass[b]
        weight = mass[b] * gravity
        for _ in range(num_substeps[b]):
            for s in range(s_count):
                i, j = first[s], second[s]
                dx = xb[j, 0] - xb[i, 0]
                dy = xb[j, 1] - xb[i, 1]
                dz = xb[j, 2] - xb[i, 2]
                length = np.sqrt(dx * dx + dy * dy + dz * dz)
                scale = max(length, 1e-12)
                ux, uy, uz = dx / scale, dy / scale, dz / scale
                rel = ((vb[j, 0] - vb[i, 0]) * ux + (vb[j, 1] - vb[i, 1]) * uy
                       + (vb[j, 2] - vb[i, 2]) * uz)
                tension = kb[s] * (length - rest_length[s])
                tension = tension + cb[s] * rel
                pull[s, 0] = tension * ux
                pull[s, 1] = tension * uy
                pull[s, 2] = tension * uz
            for node in range(n):  # the incidence product, row by row as scipy does it
                fx = fy = fz = 0.0
                for k in range(indptr[node], indptr[node + 1]):
                    sign, s = signs[k], indices[k]
                    fx += sign * pull[s, 0]
                    fy += sign * pull[s, 1]
                    fz += sign * pull[s, 2]
                force[node, 0] = fx
                force[node, 1] = fy
                force[node, 2] = fz - weight
                if air_drag > 0.0:
                    for c in range(3):
                        force[node, c] -= air_drag * vb[node, c]
            for g in range(grasp.shape[1]):
                for c in range(3):
                    grasp_force[b, g, c] = -force[grasp[b, g], c]
            for node in range(n):
                for c in range(3):
                    vb[node, c] += inv_mass * force[node, c]
                    xb[node, c] += hb * vb[node, c]
            for g in range(grasp.shape[1]):
                node = grasp[b, g]
                for c in range(2):
                    gp[b, g, c] += hb * gv[b, g, c] + step_gp * acc[b, g, c]
                    gv[b, g, c] += hb * acc[b, g, c]
                    xb[node, c] = gp[b, g, c]
                    vb[node, c] = gv[b, g, c]
                xb[node, 2] = gripper_height
                vb[node, 2] = 0.0
            if floor:
                for node in range(n):
                    if xb[node, 2] < 0.0:
                        xb[node, 2] = 0.0
                        if vb[node, 2] < 0.0:
                            vb[node, 2] = 0.0
        limit = max_speed * max_speed
        bad[b] = False
        for node in range(n):
            speed2 = vb[node, 0] * vb[node, 0] + vb[node, 1] * vb[node, 1] \
                + vb[node, 2] * vb[node, 2]
            if not speed2 <= limit:  # faster, inf or NaN
                bad[b] = True
