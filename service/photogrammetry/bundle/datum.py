"""The datum and the geometry of a block: are the adjustment's unknowns determined?

The 7 similarity directions of the exterior orientation (the datum defect of a free network,
removed by inner constraints), how many of them given control points and GNSS centres fix,
and the checks that refuse a block before it is adjusted: control that does not fix the
datum (all on a line), images with too few observations, parts that share no points and
have no datum of their own.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from numpy.typing import NDArray

from .._validate import FloatArray
from ..errors import DegenerateConfiguration, TooFewPoints
from ..rotation import rotation_derivatives, rotation_matrix
from .linearize import Data, State
from .problem import BundleProblem

__all__ = ["check_datum", "check_geometry", "datum_rank", "nullspace"]

IntArray = NDArray[np.int64]


def nullspace(st: State) -> tuple[FloatArray, FloatArray]:
    """The 7 similarity directions of the exterior orientation (6k x 7), angles scaled to m.

    A small similarity ``X -> X + t + delta x (X - Xc) + s (X - Xc)`` moves each centre by the
    same and turns every rotation by ``dR = [delta]x R``; the angle changes follow from
    ``dR = sum_a dR/da da`` by least squares. Angle rows are scaled by the mean distance of
    the centres from their centroid so that the constraint norm is in consistent units.
    """
    k = st.C.shape[0]
    Cc = st.C - st.C.mean(axis=0)
    R = rotation_matrix(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2])
    dRs = np.stack(rotation_derivatives(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2]), axis=-1)
    J = dRs.reshape(k, 9, 3)  # d vec(R) / d angles
    pinv = np.linalg.pinv(J)  # (k, 3, 9)
    H = np.zeros((k, 6, 7))
    for a in range(3):
        H[:, a, a] = 1.0
        e = np.zeros(3)
        e[a] = 1.0
        H[:, :3, 3 + a] = np.cross(e, Cc)
        E = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
        target = (E @ R).reshape(k, 9)
        H[:, 3:, 3 + a] = np.einsum("kij,kj->ki", pinv, target)
    H[:, :3, 6] = Cc
    scale = max(float(np.sqrt((Cc**2).sum(axis=1).mean())), 1.0)
    G = H.copy()
    G[:, 3:, :] *= scale
    return G.reshape(6 * k, 7), H.reshape(6 * k, 7)


def datum_rank(pts: Sequence[tuple[FloatArray, FloatArray]]) -> int:
    """How many of the 7 similarity parameters (shift, rotation, scale) the given points fix:
    the rank of the stacked ``d(point)/d(tx, ty, tz, rx, ry, rz, s) = [I, -[x]x, x]`` rows of
    their given components (finite sigma), ``x`` about their centre (the linearised spatial
    similarity, e.g. Luhmann et al., Close-Range Photogrammetry, 2014, sec. 4.4.3)."""
    if not pts:
        return 0
    rows = []
    centre = np.mean([p for p, _ in pts], axis=0)
    for p, sig in pts:
        x = p - centre
        Jp = np.zeros((3, 7))
        Jp[:, :3] = np.eye(3)
        Jp[:, 3:6] = -np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
        Jp[:, 6] = x
        for c in range(3):
            if np.isfinite(sig[c]):
                rows.append(Jp[c])
    A = np.array(rows) if rows else np.zeros((0, 7))
    sv: FloatArray = (
        np.linalg.svd(A / max(np.abs(A).max(), 1.0), compute_uv=False) if len(A) else np.zeros(0)
    )
    return int(np.sum(sv > 1e-9 * (sv[0] if len(sv) else 1.0)))


def check_datum(problem: BundleProblem, d: Data, ctrl_points: FloatArray) -> None:
    """Raise when control and GNSS together do not fix the 7 similarity parameters."""
    pts = [(ctrl_points[i], d.ctrl_sig[i]) for i in range(len(d.ctrl_idx))]
    pts += [(problem.gnss_xyz[g], d.gnss_sig[g]) for g in range(len(d.gnss_idx))]
    if not pts:
        return
    rank = datum_rank(pts)
    if rank < 7:
        n_full = int(np.sum(np.all(np.isfinite(d.ctrl_sig), axis=1)))
        raise DegenerateConfiguration(
            f"control: the control points and GNSS centres fix only {rank} of the 7 datum "
            f"parameters ({n_full} full control points; points on a line leave the rotation "
            "about it free, heights need 3 points not on a line)"
        )


def check_geometry(problem: BundleProblem, used: IntArray, ctrl_sig: FloatArray) -> list[str]:
    """Named errors for images with too few observations and blocks that fall apart.

    A block that falls into parts that share no points is accepted when every part has a
    datum of its own: its control points (``ctrl_sig``: the sigmas of the control still used,
    inf where not given) and GNSS centres fix all 7 similarity parameters
    (:func:`datum_rank`); the control then ties the parts together in the object frame.
    Returns a note naming the parts for the warnings (empty for a connected block).
    """
    k, n = problem.n_images, problem.n_points
    oi, op = problem.obs_image[used], problem.obs_point[used]
    counts = np.bincount(oi, minlength=k)
    few = np.flatnonzero(counts < 3)
    if few.size:
        names = ", ".join(f"'{problem.image_names[i]}' ({counts[i]})" for i in few[:10])
        raise TooFewPoints(f"images with fewer than 3 observations: {names}")
    # Connected components of the bipartite image-point graph.
    graph = scipy.sparse.coo_matrix((np.ones(len(oi)), (oi, k + op)), shape=(k + n, k + n))
    _, comp_all = scipy.sparse.csgraph.connected_components(graph, directed=False)
    comp = comp_all[:k]
    labels = np.unique(comp)
    if labels.size <= 1:
        return []
    groups = [[problem.image_names[i] for i in np.flatnonzero(comp == c)] for c in labels]

    def shown(g: list[str]) -> str:
        return "[" + ", ".join(g[:5]) + (", ..." if len(g) > 5 else "") + "]"

    ctrl = np.flatnonzero(np.isfinite(ctrl_sig).any(axis=1))
    gnss_comp = comp[problem.gnss_image] if problem.gnss_image.size else np.zeros(0, np.int64)
    ranks = []
    for c in labels:
        pts = [(problem.control_xyz[j], ctrl_sig[j]) for j in ctrl if comp_all[k + j] == c]
        pts += [
            (problem.gnss_xyz[g], problem.gnss_sigma_m[g]) for g in np.flatnonzero(gnss_comp == c)
        ]
        ranks.append(datum_rank(pts))
    if min(ranks) < 7:
        described = "; ".join(
            shown(g) + ("" if r == 7 else f" (control and GNSS fix {r} of its 7 datum parameters)")
            for g, r in zip(groups, ranks, strict=True)
        )
        raise DegenerateConfiguration(
            f"the block falls into {labels.size} parts that share no points: {described}; "
            "each part needs a datum of its own (3 control points not on a line) or common "
            "points with the others"
        )
    return [
        f"the block falls into {labels.size} parts that share no points, each fixed by its "
        f"own control: {'; '.join(shown(g) for g in groups)}"
    ]
