"""Space forward intersection (prostorové protínání vpřed) of many points at once.

Each object point is measured in two or more oriented images. The start is the linear
least-squares point nearest to all its rays (Hartley & Zisserman, "Multiple View Geometry",
2nd ed., sec. 12.2, in the midpoint form ``sum_i (I - d_i d_i^T) (X - C_i) = 0``), refined by
Gauss-Newton on the collinearity equations (seed, "Rovnice kolinearity"; Kraus,
"Photogrammetry", vol. 1, sec. 4.4) with the analytic Jacobians of :mod:`.collinearity`.
The normal equations of all points are formed and solved at once (one 3 x 3 system per
point, no Python loop per point).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _kernels
from ._validate import FloatArray, as_float_array, as_points, readonly, weights_for
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints

__all__ = ["IntersectionResult", "intersect"]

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
