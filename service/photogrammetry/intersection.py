"""Space forward intersection (prostorové protínání vpřed) of many points at once.

Each object point is measured in two or more oriented images. The start is the linear
least-squares point nearest to all its rays (Hartley & Zisserman, "Multiple View Geometry",
2nd ed., sec. 12.2, in the midpoint form ``sum_i (I - d_i d_i^T) (X - C_i) = 0``), refined by
Gauss-Newton on the collinearity equations (seed, "Rovnice kolinearity"; Kraus,
"Photogrammetry", vol. 1, sec. 4.4) with the analytic Jacobians of :mod:`.collinearity`.
The normal equations of all points are formed and solved at once (one 3 x 3 system per
point, no Python loop per point).

:func:`intersect_consensus` finds, for one point, the largest set of rays that agree by
their own precision (all pairs as RANSAC hypotheses) and names the rays outside it, or says
that there is no consensus (two rays that disagree: no test can say which one is wrong).
:func:`intersect_measured` builds on it for a measured (control or check) point: the rays
outside the consensus dropped unless within a floor, the kept rays intersected.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from . import _kernels
from ._validate import FloatArray, as_float_array, as_points, readonly, weights_for
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints

__all__ = [
    "IntersectionResult",
    "MeasuredPoint",
    "RayConsensus",
    "intersect",
    "intersect_consensus",
    "intersect_measured",
]

IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class IntersectionResult:
    """Intersected object points with their precision.

    Attributes
    ----------
    points : (n, 3)
        Object coordinates (m).
    residuals : (m, 2)
        Observed minus computed image coordinates of every ray (mm).
    n_rays : (n,)
        Number of observations of each point.
    dof : (n,)
        Redundancy of each point, ``2 n_rays - 3``.
    sigma0 : (n,)
        Each point's own a posteriori sigma0, ``sqrt(v'Pv / dof)`` (unitless against the
        weights; in mm when the weights are 1).
    sigma0_pooled : float
        ``sqrt(sum v'Pv / sum dof)`` over all points.
    cofactor : (n, 3, 3)
        Inverse normal matrix ``(J'PJ)^-1`` of each point (a priori covariance).
    covariance : (n, 3, 3)
        ``sigma0_pooled**2 * cofactor`` (m^2): per-point sigma0 has too few degrees of
        freedom to scale its own covariance honestly.
    iterations : int
    """

    points: FloatArray
    residuals: FloatArray
    n_rays: IntArray
    dof: IntArray
    sigma0: FloatArray
    sigma0_pooled: float
    cofactor: FloatArray
    covariance: FloatArray
    iterations: int


def intersect(
    *,
    image_mm: ArrayLike,
    point_index: ArrayLike,
    image_index: ArrayLike,
    position: ArrayLike,
    rotation: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
    weights: ArrayLike | None = None,
    max_iterations: int = 20,
    tolerance_m: float = 1e-9,
) -> IntersectionResult:
    """Intersect object points from their measurements in oriented images.

    Parameters
    ----------
    image_mm : (m, 2)
        Image coordinates of the observations (mm, ideal: distortion already removed).
    point_index : (m,)
        Point number of each observation, ``0 .. n-1``; every point needs rays from at least
        two different images.
    image_index : (m,)
        Image number of each observation, ``0 .. k-1``.
    position : (k, 3), rotation : (k, 3, 3)
        Projection centres (m) and image-to-object rotations of the images.
    focal_mm : scalar or (k,)
    principal_point_mm : (2,) or (k, 2)
    weights : (m,) or (m, 2), optional
        Inverse variances of the image coordinates (1/mm^2); default 1.
    max_iterations, tolerance_m
        Gauss-Newton stops when no point moves more than ``tolerance_m`` (m).

    Returns
    -------
    IntersectionResult

    Raises
    ------
    TooFewPoints
        A point without rays from two different images (named).
    DegenerateConfiguration
        A point whose rays are parallel, or that lies behind an image measuring it (named).
    """
    xy = as_points("image_mm", image_mm, 2)
    m = xy.shape[0]
    pidx = np.asarray(point_index)
    iidx = np.asarray(image_index)
    if pidx.shape != (m,) or iidx.shape != (m,):
        raise ShapeMismatch(
            f"point_index and image_index: expected shape ({m},), got {pidx.shape}, {iidx.shape}"
        )
    if m == 0:
        raise TooFewPoints("image_mm: no observations")
    if not (np.issubdtype(pidx.dtype, np.integer) and np.issubdtype(iidx.dtype, np.integer)):
        raise ShapeMismatch("point_index and image_index: must be integer arrays")
    pidx = pidx.astype(np.int64)
    iidx = iidx.astype(np.int64)
    C = as_points("position", position, 3)
    k = C.shape[0]
    R = as_float_array("rotation", rotation).reshape(-1, 3, 3) if k else np.zeros((0, 3, 3))
    if R.shape != (k, 3, 3):
        raise ShapeMismatch(f"rotation: expected shape ({k}, 3, 3), got {R.shape}")
    if pidx.min() < 0 or iidx.min() < 0 or iidx.max() >= k:
        raise ShapeMismatch("point_index/image_index: index out of range")
    f = np.broadcast_to(as_float_array("focal_mm", focal_mm), (k,))
    pp = np.broadcast_to(as_float_array("principal_point_mm", principal_point_mm), (k, 2))
    W = weights_for("weights", weights, m, 2)
    n = int(pidx.max()) + 1

    u = np.ascontiguousarray(xy[:, 0] - pp[iidx, 0])
    w = np.ascontiguousarray(xy[:, 1] - pp[iidx, 1])
    status, where, iterations, X, v, Q, vpv = _kernels.intersect_points(
        u,
        w,
        pidx,
        iidx,
        np.ascontiguousarray(R),
        np.ascontiguousarray(C),
        np.ascontiguousarray(f, dtype=np.float64),
        np.ascontiguousarray(W[:, 0]),
        np.ascontiguousarray(W[:, 1]),
        n,
        int(max_iterations),
        float(tolerance_m),
    )
    if status == _kernels.FEW_IMAGES:
        count = len(np.unique(iidx[pidx == where]))
        raise TooFewPoints(
            f"point {where}: measured in {count} image(s), at least 2 different needed"
        )
    if status == _kernels.SINGULAR:
        raise DegenerateConfiguration(f"point {where}: its rays are (nearly) parallel")
    if status == _kernels.BEHIND:
        raise DegenerateConfiguration(
            f"point {int(pidx[where])}: lies behind image {int(iidx[where])}"
        )
    if status == _kernels.NO_CONVERGENCE:
        raise NoConvergence(f"intersection: no convergence in {max_iterations} iterations")
    n_rays = np.bincount(pidx, minlength=n).astype(np.int64)
    dof = 2 * n_rays - 3
    sigma0 = np.sqrt(vpv / dof)
    pooled = float(np.sqrt(vpv.sum() / dof.sum()))
    return IntersectionResult(
        points=readonly(X),
        residuals=readonly(v),
        n_rays=n_rays,
        dof=dof,
        sigma0=readonly(sigma0),
        sigma0_pooled=pooled,
        cofactor=readonly(Q),
        covariance=readonly(pooled**2 * Q),
        iterations=iterations,
    )


# -- consensus of the rays of one point ------------------------------------------------------

ConsensusStatus = Literal["consensus", "two_rays", "no_consensus", "ambiguous"]


@dataclass(frozen=True)
class RayConsensus:
    """The largest set of mutually consistent rays of one object point.

    Attributes
    ----------
    status : {"consensus", "two_rays", "no_consensus", "ambiguous"}
        ``consensus``: one largest consistent set (of 2 or more rays) among 3 or more; the
        rays outside it are left out (``outliers``). ``two_rays``: only two rays (from two
        images), and they agree: their one-degree-of-freedom test passed, but a wrong ray
        among them could not be named. ``no_consensus``: no two rays agree (e.g. two rays
        that disagree: no test can say which one is wrong). ``ambiguous``: two or more
        different sets of the same largest size agree (e.g. of three rays each pair agrees
        but not all three): the data cannot tell which ray is wrong.
    inliers : (m,) bool
        The consensus set (all False unless ``status`` is ``consensus`` or ``two_rays``).
    outliers : (k,) int
        Indices of the rays left out (``consensus`` only).
    point : (3,) or None
        The intersection of the consensus rays.
    covariance : (3, 3) or None
        Its a-priori covariance ``(J'PJ)^-1`` (m^2, from the rays' sigmas).
    statistic : (m,)
        Each ray's test statistic ``v' C^-1 v`` against the intersection of the *other*
        consensus rays, ``C = sigma^2 I + A Q A'`` (its own noise plus the propagated
        precision of that intersection, ``A`` the 2 x 3 Jacobian of the projection): chi^2
        with 2 degrees of freedom for a good ray. NaN where it cannot be computed (fewer than
        two other consensus rays from different images).
    residual_mm : (m,)
        The length of that residual (mm), NaN where not computed.
    threshold : float
        The critical value of the 2-dof statistic (``chi2.ppf(1 - alpha, 2)``).
    candidates : tuple of tuple of int
        With ``ambiguous``: the competing largest sets.
    """

    status: ConsensusStatus
    inliers: NDArray[np.bool_]
    outliers: IntArray
    point: FloatArray | None
    covariance: FloatArray | None
    statistic: FloatArray
    residual_mm: FloatArray
    threshold: float
    candidates: tuple[tuple[int, ...], ...] = ()

    def no_consensus_reason(self, images: Sequence[str]) -> str:
        """Why the rays have no consensus (``status`` ``no_consensus`` or ``ambiguous``, or
        two rays), each ray named by its image (``images``, one name per ray)."""
        if len(images) == 2:
            return (
                "its 2 rays (images "
                + ", ".join(f"'{i}'" for i in images)
                + ") disagree: no test can say which measurement is wrong"
            )
        listed = ", ".join(repr(i) for i in images)
        head = f"its {len(images)} rays (images {listed}) have no consensus"
        if self.status != "ambiguous":
            return head + ": no two of them agree"
        sets = "; ".join("+".join(repr(images[j]) for j in cand) for cand in self.candidates)
        return (
            head
            + f": equally large sets agree ({sets}), the data cannot tell which measurement is "
            "wrong"
        )


def _project_one(
    X: FloatArray, C: FloatArray, R: FloatArray, f: FloatArray, pp: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Image coordinates ``(m, 2)`` of one point in ``m`` images and their Jacobians by
    the point ``(m, 2, 3)`` (CONVENTIONS.md collinearity: ``q = R^T (X - C)``,
    ``x = x0 - f q1/q3``, ``y = y0 - f q2/q3``)."""
    q = np.einsum("kji,kj->ki", R, X[None, :] - C)
    q3 = q[:, 2]
    xy = pp - f[:, None] * q[:, :2] / q3[:, None]
    dq = np.zeros((q.shape[0], 2, 3))
    dq[:, 0, 0] = -f / q3
    dq[:, 1, 1] = -f / q3
    dq[:, 0, 2] = f * q[:, 0] / q3**2
    dq[:, 1, 2] = f * q[:, 1] / q3**2
    A = np.einsum("kab,kcb->kac", dq, R)  # dq/dX = R^T
    return xy, A


def intersect_consensus(
    *,
    image_mm: ArrayLike,
    image_index: ArrayLike,
    position: ArrayLike,
    rotation: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
    sigma_mm: ArrayLike,
    alpha: float = 0.001,
    max_pairs: int = 400,
    seed: int = 0,
) -> RayConsensus:
    """Find the largest set of mutually consistent rays of one point and intersect it.

    Unlike dropping the ray farthest from the intersection of all (which a wrong ray pulls
    towards itself, so that a good ray can look worst), every pair of rays from two images
    is intersected (RANSAC with all pairs: Fischler & Bolles, CACM 24(6), 1981; with more
    than ``max_pairs`` pairs a seeded random sample of them); a pair is a candidate when its
    own one-degree-of-freedom test passes (``v'Pv <= chi2.ppf(1 - alpha, 1)``), and it
    collects every ray whose statistic against the pair's intersection (module attribute
    :attr:`RayConsensus.statistic`: the ray's sigma and the intersection's propagated
    precision, Foerstner & Wrobel, "Photogrammetric Computer Vision", 2016, sec. 4.6) is
    within ``chi2.ppf(1 - alpha, 2)``. The set is re-intersected and re-tested (each member
    against the intersection of the other members, each non-member against that of all
    members) until it no longer changes. The largest set wins; equal largest sets that
    differ make the result ``ambiguous``.

    Parameters
    ----------
    image_mm : (m, 2)
        The point's image coordinates (ideal mm) in its images.
    image_index : (m,)
        Image of each ray, into ``position``/``rotation``.
    position, rotation, focal_mm, principal_point_mm
        As :func:`intersect`.
    sigma_mm : scalar or (m,)
        Standard deviation of each image coordinate (mm): the measurement's and the
        orientation's uncertainty together.
    alpha : float
        Significance level of each test.
    max_pairs, seed
        Limit of the pairs tried, and the seed of their sample.

    Returns
    -------
    RayConsensus

    Raises
    ------
    TooFewPoints
        Fewer than two rays from different images.
    ShapeMismatch
        Bad shapes, ``sigma_mm`` not > 0, ``alpha`` outside (0, 1).
    """
    xy = as_points("image_mm", image_mm, 2)
    m = xy.shape[0]
    ii = np.asarray(image_index)
    if ii.shape != (m,) or not np.issubdtype(ii.dtype, np.integer):
        raise ShapeMismatch(f"image_index: expected an integer array of shape ({m},)")
    ii = ii.astype(np.int64)
    C = as_points("position", position, 3)
    k = C.shape[0]
    R = as_float_array("rotation", rotation).reshape(-1, 3, 3)
    if R.shape != (k, 3, 3):
        raise ShapeMismatch(f"rotation: expected shape ({k}, 3, 3), got {R.shape}")
    if m and (ii.min() < 0 or ii.max() >= k):
        raise ShapeMismatch("image_index: index out of range")
    f_all = np.broadcast_to(as_float_array("focal_mm", focal_mm), (k,))
    pp_all = np.broadcast_to(as_float_array("principal_point_mm", principal_point_mm), (k, 2))
    sig = np.broadcast_to(as_float_array("sigma_mm", sigma_mm), (m,)).astype(np.float64)
    if np.any(sig <= 0):
        raise ShapeMismatch("sigma_mm: must be > 0")
    if not 0.0 < alpha < 1.0:
        raise ShapeMismatch(f"alpha: must be in (0, 1), got {alpha}")
    if len(np.unique(ii)) < 2:
        raise TooFewPoints(f"rays: {m} ray(s) from {len(np.unique(ii))} image(s), 2 images needed")
    Cr, Rr, fr, ppr = C[ii], R[ii], np.asarray(f_all[ii]), np.asarray(pp_all[ii])
    crit1 = float(chi2.ppf(1.0 - alpha, 1))
    crit2 = float(chi2.ppf(1.0 - alpha, 2))
    w = 1.0 / sig**2

    def solve(sel: NDArray[np.int64]) -> tuple[FloatArray, FloatArray, float] | None:
        if len(np.unique(ii[sel])) < 2:
            return None
        try:
            res = intersect(
                image_mm=xy[sel],
                point_index=np.zeros(sel.size, dtype=np.int64),
                image_index=np.arange(sel.size, dtype=np.int64),
                position=Cr[sel],
                rotation=Rr[sel],
                focal_mm=fr[sel],
                principal_point_mm=ppr[sel],
                weights=w[sel],
            )
        except (DegenerateConfiguration, NoConvergence, TooFewPoints):
            return None
        v = res.residuals
        return res.points[0], res.cofactor[0], float(np.sum(w[sel, None] * v**2))

    def statistic(j: int, X: FloatArray, Q: FloatArray) -> tuple[float, float]:
        """Ray ``j`` against a point ``X`` (cofactor ``Q``) that it did not help to fix."""
        xy_c, A = _project_one(X, Cr[j : j + 1], Rr[j : j + 1], fr[j : j + 1], ppr[j : j + 1])
        v = xy[j] - xy_c[0]
        cov = sig[j] ** 2 * np.eye(2) + A[0] @ Q @ A[0].T
        try:
            t = float(v @ np.linalg.solve(cov, v))
        except np.linalg.LinAlgError:
            return np.nan, float(np.hypot(*v))
        return t, float(np.hypot(*v))

    def grow(members: NDArray[np.int64]) -> tuple[NDArray[np.bool_], float] | None:
        """Iterate a set to its fixed point; None when its own test fails."""
        inside = np.zeros(m, dtype=bool)
        inside[members] = True
        for _ in range(10):
            sel = np.flatnonzero(inside)
            got = solve(sel)
            if got is None:
                return None
            X, Q, vpv = got
            dof = 2 * sel.size - 3
            if vpv > float(chi2.ppf(1.0 - alpha, dof)):
                if sel.size <= 2:
                    return None
                # drop the member worst against the others, then continue
                stats = np.array([_loo(int(j), sel)[0] for j in sel])
                inside[sel[int(np.nanargmax(stats))]] = False
                continue
            new = inside.copy()
            for j in range(m):
                if not inside[j]:
                    new[j] = statistic(j, X, Q)[0] <= crit2
            if np.array_equal(new, inside):
                return inside, vpv
            inside = new
        return inside, vpv

    def _loo(j: int, sel: NDArray[np.int64]) -> tuple[float, float]:
        rest = sel[sel != j]
        got = solve(rest)
        if got is None:
            return np.nan, np.nan
        return statistic(j, got[0], got[1])

    pairs = [(a, b) for a, b in combinations(range(m), 2) if ii[a] != ii[b]]
    if len(pairs) > max_pairs:
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(pairs), size=max_pairs, replace=False)
        pairs = [pairs[int(t)] for t in np.sort(pick)]
    sets: dict[tuple[int, ...], float] = {}
    for a, b in pairs:
        if any(a in found and b in found for found in sets):
            continue  # this pair grows into a set already found
        got = solve(np.array([a, b]))
        if got is None or got[2] > crit1:
            continue
        grown = grow(np.array([a, b]))
        if grown is not None and grown[0].sum() >= 2:
            sets.setdefault(tuple(int(t) for t in np.flatnonzero(grown[0])), grown[1])
    nan = np.full(m, np.nan)
    empty = np.zeros(m, dtype=bool)
    none = np.zeros(0, dtype=np.int64)
    if not sets:
        return RayConsensus("no_consensus", empty, none, None, None, nan, nan, crit2)
    size = max(len(s) for s in sets)
    best = [s for s in sets if len(s) == size]
    if len(best) > 1:
        return RayConsensus(
            "ambiguous", empty, none, None, None, nan, nan, crit2, tuple(sorted(best))
        )
    members = np.array(best[0], dtype=np.int64)
    inliers = np.zeros(m, dtype=bool)
    inliers[members] = True
    got = solve(members)
    assert got is not None
    X, Q, _ = got
    stat = np.full(m, np.nan)
    dist = np.full(m, np.nan)
    for j in range(m):
        stat[j], dist[j] = _loo(j, members) if inliers[j] else statistic(j, X, Q)
    status: ConsensusStatus = "two_rays" if m == 2 else "consensus"
    return RayConsensus(
        status,
        inliers,
        np.flatnonzero(~inliers).astype(np.int64),
        readonly(X),
        readonly(Q),
        readonly(stat),
        readonly(dist),
        crit2,
    )


# -- a measured point: consensus, a floor for dropping, the intersection of the kept rays ----


@dataclass(frozen=True)
class MeasuredPoint:
    """One measured point's rays tested and the kept ones intersected
    (:func:`intersect_measured`).

    Attributes
    ----------
    consensus : RayConsensus
        The consensus test of all its rays (status, per-ray statistic and residual).
    kept : (m,) bool
        The rays used: the consensus set and the rays outside it within ``floor_mm``; all
        False when the rays have no consensus (``status`` ``no_consensus`` or
        ``ambiguous``: the point cannot be intersected without a guess).
    dropped : (k,) int
        The rays left out (indices), each farther than the floor from the intersection of
        the consensus rays and failing its test.
    point : (3,) or None
        The intersection of the kept rays (None without consensus).
    cofactor : (3, 3) or None
        Its a-priori covariance ``(J'PJ)^-1`` from the rays' sigmas.
    """

    consensus: RayConsensus
    kept: NDArray[np.bool_]
    dropped: IntArray
    point: FloatArray | None
    cofactor: FloatArray | None

    @property
    def status(self) -> ConsensusStatus:
        return self.consensus.status


def intersect_measured(
    *,
    image_mm: ArrayLike,
    image_index: ArrayLike,
    position: ArrayLike,
    rotation: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
    sigma_mm: ArrayLike,
    floor_mm: ArrayLike = 0.0,
    alpha: float = 0.001,
) -> MeasuredPoint:
    """Test one measured point's rays, drop the wrong ones and intersect the rest.

    The rays' consensus (:func:`intersect_consensus`: the largest set that agrees by the
    rays' own precision, so that a wrong ray cannot pull the intersection towards itself and
    make a good one look worst) decides which rays are wrong; a ray outside the consensus
    whose residual against the intersection of the consensus rays is within ``floor_mm`` is
    kept all the same (a floor: a measurement is never dropped for less, e.g. when the
    stated sigmas are optimistic). The kept rays are intersected with the weights
    ``1 / sigma_mm**2`` (:func:`intersect`) when they differ from the consensus set.

    Parameters
    ----------
    image_mm, image_index, position, rotation, focal_mm, principal_point_mm, sigma_mm, alpha
        As :func:`intersect_consensus`.
    floor_mm : scalar or (m,)
        The residual (mm) up to which a ray is never dropped.

    Returns
    -------
    MeasuredPoint

    Raises
    ------
    TooFewPoints
        Fewer than two rays from different images.
    DegenerateConfiguration, NoConvergence
        The kept rays cannot be intersected (from :func:`intersect`).
    """
    xy = as_points("image_mm", image_mm, 2)
    m = xy.shape[0]
    cons = intersect_consensus(
        image_mm=xy,
        image_index=image_index,
        position=position,
        rotation=rotation,
        focal_mm=focal_mm,
        principal_point_mm=principal_point_mm,
        sigma_mm=sigma_mm,
        alpha=alpha,
    )
    if cons.status in ("no_consensus", "ambiguous"):
        none = np.zeros(0, dtype=np.int64)
        return MeasuredPoint(cons, np.zeros(m, dtype=bool), none, None, None)
    floor = np.broadcast_to(as_float_array("floor_mm", floor_mm), (m,))
    # a NaN residual (not computed) is not within the floor
    kept = cons.inliers | (np.nan_to_num(cons.residual_mm, nan=np.inf) <= floor)
    point, cof = cons.point, cons.covariance
    if point is None or cof is None or not np.array_equal(kept, cons.inliers):
        sel = np.flatnonzero(kept)
        sig = np.broadcast_to(as_float_array("sigma_mm", sigma_mm), (m,))
        res = intersect(
            image_mm=xy[sel],
            point_index=np.zeros(sel.size, dtype=np.int64),
            image_index=np.asarray(image_index)[sel],
            position=position,
            rotation=rotation,
            focal_mm=focal_mm,
            principal_point_mm=principal_point_mm,
            weights=1.0 / sig[sel] ** 2,
        )
        point, cof = res.points[0], res.cofactor[0]
    return MeasuredPoint(
        cons,
        kept,
        np.flatnonzero(~kept).astype(np.int64),
        readonly(np.asarray(point)),
        readonly(np.asarray(cof)),
    )
