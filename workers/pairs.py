"""Image pairs for matching: every pair, neighbours along the strips, or nearest neighbours
by approximate position.

Plain Python and numpy/scipy, no pycolmap (pyproject's import contracts):
:func:`workers.colmap.match` checks the names and positions, takes the pairs from here and
hands them to pycolmap. Every pair is a tuple of two names, each pair once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

__all__ = ["exhaustive_pairs", "sequential_pairs", "spatial_pairs"]


def exhaustive_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """Every pair ``(names[i], names[j])`` with ``i < j``, in that order."""
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def sequential_pairs(order: Sequence[str], *, overlap: int) -> list[tuple[str, str]]:
    """Each image of ``order`` (strip order) with the next ``overlap`` images:
    ``(order[i], order[j])`` for ``i < j <= i + overlap``."""
    return [
        (order[i], order[j])
        for i in range(len(order))
        for j in range(i + 1, min(i + 1 + overlap, len(order)))
    ]


def spatial_pairs(
    names: Sequence[str],
    xyz: ArrayLike,
    *,
    max_neighbours: int,
    max_distance: float | None = None,
    ignore_z: bool = False,
) -> list[tuple[str, str]]:
    """Each image with up to ``max_neighbours`` nearest others (scipy ``cKDTree``) nearer than
    ``max_distance`` (None: no limit).

    Parameters
    ----------
    names : sequence of str
    xyz : (n, 3)
        Approximate positions of ``names`` (finite; e.g. projection centres from GNSS).
    max_neighbours : int
    max_distance : float, optional
        In the units of ``xyz``; a neighbour at exactly this distance is left out (scipy's
        ``distance_upper_bound``).
    ignore_z : bool
        Distances in x, y only.

    Returns
    -------
    list of (str, str)
        ``(names[i], names[j])`` with ``i < j``, each pair once (a neighbour of either image),
        sorted by ``(i, j)``.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.shape != (len(names), 3):
        raise ValueError(f"xyz: expected ({len(names)}, 3), got {pts.shape}")
    if ignore_z:
        pts = pts[:, :2]
    k = min(max_neighbours + 1, len(names))
    dist, idx = cKDTree(pts).query(
        pts, k=k, distance_upper_bound=np.inf if max_distance is None else max_distance
    )
    dist = np.asarray(dist).reshape(len(names), k)
    idx = np.asarray(idx).reshape(len(names), k)
    rows = np.repeat(np.arange(len(names)), k)
    cols = idx.ravel()
    ok = np.isfinite(dist.ravel()) & (cols != rows) & (cols < len(names))
    a, b = np.minimum(rows[ok], cols[ok]), np.maximum(rows[ok], cols[ok])
    uniq = np.unique(np.column_stack([a, b]), axis=0) if a.size else np.empty((0, 2), int)
    return [(names[int(i)], names[int(j)]) for i, j in uniq]
