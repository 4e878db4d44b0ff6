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
"""

from __future__ import annotations

import importlib.util
import os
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
    from numba import njit
else:
    njit = _not_compiled


@njit(cache=True)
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
    pull = np.empty((s_count, 3))
    force = np.empty((n, 3))
    for b in range(num_envs):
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
