"""Virtual points on the faces of the bounding box (Section IV-B, docs/design.md §7).

The points are stored as normalised BB coordinates ``s_l in [-1/2, 1/2]^3``, so that for
dimensions d the point is ``p_vl = diag(d) s_l`` (BB frame, origin c). They are the
surface nodes of an ``a x b x c`` lattice over the box: ``abc - (a-2)(b-2)(c-2)`` points.
The paper's ``L = 488`` on the 2 x 3 x ~1 m box is exactly the 12 x 16 x 4 lattice.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check


def lattice_count(lattice: tuple[int, int, int]) -> int:
    """Number of surface nodes of an ``a x b x c`` lattice (each >= 2)."""
    a, b, c = lattice
    return a * b * c - max(a - 2, 0) * max(b - 2, 0) * max(c - 2, 0)


def choose_lattice(count: int, dims: tuple[float, float, float]) -> tuple[int, int, int]:
    """Lattice whose surface-node count is nearest ``count`` with the most even spacing.

    Args:
        count: wanted number of points L >= 8.
        dims: nominal box dimensions (m) that set the aspect of the spacing.
    """
    count = check.integer_at_least("count", count, 8)
    d = np.array([check.positive(f"dims[{i}]", v) for i, v in enumerate(dims)])
    best: tuple[int, float, tuple[int, int, int]] | None = None
    top = int(np.ceil(np.sqrt(count))) + 3
    for a, b, c in itertools.product(range(2, top), repeat=3):
        lattice = (a, b, c)
        miss = abs(lattice_count(lattice) - count)
        if best is not None and miss > best[0]:
            continue
        spacing = d / (np.array(lattice) - 1)
        unevenness = float(spacing.max() / spacing.min())
        if best is None or (miss, unevenness) < (best[0], best[1]):
            best = (miss, unevenness, lattice)
    assert best is not None
    return best[2]


def face_points(
    count: int = 488,
    dims: tuple[float, float, float] = (2.0, 3.0, 1.0),
    lattice: tuple[int, int, int] | None = None,
) -> NDArray[np.float64]:
    """Normalised virtual points ``(L, 3)`` spread evenly over the six faces of the box.

    Args:
        count: wanted L (the nearest achievable lattice count is used; ``len`` of the
            result is the actual L).
        dims: nominal box dimensions (m) that set the lattice's aspect.
        lattice: explicit ``(a, b, c)`` lattice (overrides ``count`` and ``dims``).
    """
    if lattice is None:
        lattice = choose_lattice(count, dims)
    if len(lattice) != 3 or any(int(n) < 2 for n in lattice):
        raise ValueError(f"lattice must be three integers >= 2, got {lattice!r}")
    axes = [np.linspace(-0.5, 0.5, int(n)) for n in lattice]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on_surface = np.any(np.isclose(np.abs(grid), 0.5), axis=1)
    return grid[on_surface]
