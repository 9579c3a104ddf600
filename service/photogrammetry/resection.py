"""Space resection (prostorové protínání zpět): the exterior orientation of one image.

The six elements X0, Y0, Z0, omega, phi, kappa of one image are found from three or more
control points with known object coordinates and measured image coordinates, without any
initial values:

1. **Closed form.** Grunert's solution of the perspective-three-point problem, in the form
   reviewed by Haralick, Lee, Ottenberg & Nölle, "Review and analysis of solutions of the three
   point perspective pose estimation problem", IJCV 13(3), 1994, sec. 3.1 (the quartic in
   ``v = s3 / s1``), is solved for several well-spread triples of the points at once. The
   distances ``s1, s2, s3`` are polished by Newton's method on the three law-of-cosines
   equations, and each candidate pose follows from the three points in image space and in
   object space by the least-squares rotation of Arun, Huang & Blostein (IEEE PAMI 9(5), 1987).
   Candidates that put any point behind the camera are rejected (CONVENTIONS.md, Rotation: the
   image vector is ``(x - x0, y - y0, -f)``, so a point in front has ``(R^T (X - X0))_3 < 0``);
   the others are scored by the weighted sum of squared reprojection errors over all points.
2. **Refinement.** The best candidates are refined by Levenberg-Marquardt (Gauss-Newton with
   Marquardt's diagonal damping) on the collinearity equations of the seed (section "Rovnice
   kolinearity"; CONVENTIONS.md) with the analytic Jacobian
   :attr:`.collinearity.ProjectionJacobians.d_exterior` (the classical resection by the
   linearised collinearity equations, e.g. Kraus, "Photogrammetry", vol. 1; the damping of
   Marquardt, SIAM J. Appl. Math. 11(2), 1963). The lowest final cost wins.

Precision follows the usual least-squares rules (Gauss-Markov model, e.g. Mikhail & Ackermann,
"Observations and Least Squares", 1976): residuals ``v = observed - computed``,
``sigma0^2 = v'Pv / (r - 6)`` with ``r`` the number of image coordinates of positive weight,
covariance ``sigma0^2 (J'PJ)^-1``.

Object coordinates are reduced to their centroid internally, so that map coordinates of
millions of metres lose no precision.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import (
    FloatArray,
    as_float_array,
    as_points,
    positive_scalar,
    readonly,
    same_length,
    weights_for,
)
from .collinearity import project_with_jacobians
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints
from .rotation import angles_from_matrix, rotation_matrix

__all__ = ["ResectionResult", "resect"]

IntArray = NDArray[np.int64]

#: Second singular value of the centred points, relative to the first, below which the points
#: count as collinear.
_COLLINEAR_TOL = 1e-8
#: Number of well-spread points (farthest-point sampling) from which triples are drawn.
_SPREAD_POINTS = 7
#: Number of triples (largest image triangles first) solved by the closed form.
_MAX_TRIPLES = 8
#: At most this many distinct closed-form candidates are refined (P3P has up to 4 solutions).
_MAX_REFINED = 4
#: A candidate is refined only if its cost is below this factor times the best refined cost.
_REFINE_FACTOR = 100.0
#: Solutions whose RMS reprojection error is within this times f (mm) of the best are ties.
_TIE_PER_F = 1e-9
#: Start poses within this (relative to the point spread, and in rotation-matrix elements) of a
#: refined solution are not refined again.
_NEAR = 1e-2
#: Refined solutions closer than this count as the same solution.
_SAME = 1e-6


@dataclass(frozen=True)
class ResectionResult:
    """Exterior orientation of one image by space resection.

    Attributes
    ----------
    position : (3,)
        Projection centre X0, Y0, Z0 (m, in the frame of ``object_xyz``).
    rotation : (3, 3)
        Image-to-object rotation ``R = Rx(omega) Ry(phi) Rz(kappa)`` (CONVENTIONS.md).
    angles : (3,)
        omega, phi, kappa (radians); phi in [-90, 90] deg, omega and kappa in (-180, 180] deg.
    residuals : (n, 2)
        Observed minus computed image coordinates (mm) of every point, also of those with
        zero weight.
    sigma0 : float
        A posteriori standard deviation of unit weight ``sqrt(v'Pv / dof)``: in mm with the
        default weights of 1, unitless with weights ``1 / sigma**2``. NaN when ``dof == 0``.
    dof : int
        Redundancy: the number of image coordinates of positive weight minus 6, that is
        ``2 n - 6`` with the default weights.
    cofactor : (6, 6)
        ``(J'PJ)^-1`` in the order X0, Y0, Z0 (m), omega, phi, kappa (rad): the covariance for
        an a priori sigma0 of 1. Given also when ``dof == 0``.
    covariance : (6, 6)
        ``sigma0**2 (J'PJ)^-1`` in the same order (m^2, m rad, rad^2). With ``dof == 0``
        (three points) there is no redundancy to estimate sigma0 from and every element is
        NaN: scale ``cofactor`` by an a priori variance instead.
    iterations : int
        Levenberg-Marquardt iterations (accepted and rejected steps) of the returned solution.
    ambiguous : bool
        ``n_solutions > 1``: more than one pose in front of the camera fits the observations
        equally well. This is the rule with three points, where P3P has up to four solutions;
        the returned one is then the one with the least tilt (angle between the camera axis
        and the nadir), unless ``initial`` selected another.
    n_solutions : int
        Number of distinct poses found whose RMS reprojection error is within ``1e-9 f`` of
        the returned one's (only with three points is more than one searched for when
        ``initial`` is given).
    """

    position: FloatArray
    rotation: FloatArray
    angles: FloatArray
    residuals: FloatArray
    sigma0: float
    dof: int
    cofactor: FloatArray
    covariance: FloatArray
    iterations: int
    ambiguous: bool
    n_solutions: int

    @property
    def std(self) -> FloatArray:
        """Standard deviations of X0, Y0, Z0 (m), omega, phi, kappa (rad) from ``covariance``."""
        return readonly(np.sqrt(np.diag(self.covariance)))


@dataclass(frozen=True)
class _Fit:
    """One refined solution (centre reduced to the centroid)."""

    position: FloatArray
    angles: FloatArray
    rotation: FloatArray
    cost: float
    iterations: int


def _check_spread(name: str, pts: FloatArray, what: str) -> None:
    """Raise DegenerateConfiguration if the points coincide or lie on one line."""
    centred = pts - pts.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] <= 1e-12 * max(1.0, float(np.abs(pts).max())):
        raise DegenerateConfiguration(f"{name}: all points coincide")
    if s[1] <= _COLLINEAR_TOL * s[0]:
        raise DegenerateConfiguration(f"{name}: the points are collinear{what}")


def _tilt(R: FloatArray) -> FloatArray:
    """Angle between the camera axis ``R (0, 0, -1)`` and the nadir ``(0, 0, -1)`` (rad)."""
    return np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0))


def _spread_triples(xy: FloatArray) -> IntArray:
    """Well-spread triples (T, 3) of image points, largest triangles first.

    Farthest-point sampling picks up to ``_SPREAD_POINTS`` points (the first one farthest from
    the centroid); of all their triples the ``_MAX_TRIPLES`` with the largest area are kept.
    """
    n = xy.shape[0]
    centred = xy - xy.mean(axis=0)
    chosen = [int(np.argmax(np.einsum("ij,ij->i", centred, centred)))]
    dmin = np.linalg.norm(xy - xy[chosen[0]], axis=1)
    while len(chosen) < min(n, _SPREAD_POINTS):
        nxt = int(np.argmax(dmin))
        if dmin[nxt] == 0:
            break
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(xy - xy[nxt], axis=1))
    triples = np.array(list(combinations(chosen, 3)), dtype=np.int64).reshape(-1, 3)
    a = xy[triples[:, 1]] - xy[triples[:, 0]]
    b = xy[triples[:, 2]] - xy[triples[:, 0]]
    area = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    order = np.argsort(-area, kind="stable")
    if order.size:
        order = order[area[order] > 1e-6 * area[order[0]]]
    out: IntArray = triples[order[:_MAX_TRIPLES]]
    return out


def _grunert(bear: FloatArray, pts: FloatArray) -> tuple[FloatArray, IntArray]:
    """Distances ``(s1, s2, s3)`` of all P3P solutions of many triples at once.

    Parameters
    ----------
    bear : (T, 3, 3)
        Unit image-space bearings of the three points of each triple.
    pts : (T, 3, 3)
        Their object coordinates.

    Returns
    -------
    s : (k, 3)
        Positive distances from the projection centre of every real solution.
    triple : (k,)
        The triple each solution belongs to.

    Notes
    -----
    Grunert's quartic ``A4 v^4 + A3 v^3 + A2 v^2 + A1 v + A0 = 0`` in ``v = s3 / s1`` and the
    back-substitution ``u = s2 / s1``, ``s1^2 = b^2 / (1 + v^2 - 2 v cos(beta))``, as in
    Haralick et al. (1994), sec. 3.1 (``a, b, c`` the sides opposite the bearings' angles
    ``alpha = (j2, j3)``, ``beta = (j1, j3)``, ``gamma = (j1, j2)``). The roots come from the
    companion matrix and are polished by Newton's method on the quartic; then ``s`` is
    polished by Newton's method on the three law-of-cosines equations of their sec. 2.
    """
    a2 = np.sum((pts[:, 1] - pts[:, 2]) ** 2, axis=-1)
    b2 = np.sum((pts[:, 0] - pts[:, 2]) ** 2, axis=-1)
    c2 = np.sum((pts[:, 0] - pts[:, 1]) ** 2, axis=-1)
    ca = np.einsum("ti,ti->t", bear[:, 1], bear[:, 2])
    cb = np.einsum("ti,ti->t", bear[:, 0], bear[:, 2])
    cg = np.einsum("ti,ti->t", bear[:, 0], bear[:, 1])
    valid = (np.minimum(np.minimum(a2, b2), c2) > 0) & (np.maximum(np.maximum(ca, cb), cg) < 1)
    b2 = np.where(valid, b2, 1.0)
    amc = (a2 - c2) / b2
    apc = (a2 + c2) / b2
    A = np.empty((bear.shape[0], 5))
    A[:, 0] = (amc - 1) ** 2 - 4 * c2 / b2 * ca**2
    A[:, 1] = 4 * (amc * (1 - amc) * cb - (1 - apc) * ca * cg + 2 * c2 / b2 * ca**2 * cb)
    A[:, 2] = 2 * (
        amc**2
        - 1
        + 2 * amc**2 * cb**2
        + 2 * (b2 - c2) / b2 * ca**2
        - 4 * apc * ca * cb * cg
        + 2 * (b2 - a2) / b2 * cg**2
    )
    A[:, 3] = 4 * (-amc * (1 + amc) * cb + 2 * a2 / b2 * cg**2 * cb - (1 - apc) * ca * cg)
    A[:, 4] = (1 + amc) ** 2 - 4 * a2 / b2 * cg**2
    A[~valid] = 0.0
    quartic = valid & (np.abs(A[:, 0]) > 1e-10 * np.abs(A).max(axis=1))
    roots = np.full((A.shape[0], 4), np.nan, dtype=complex)
    if np.any(quartic):
        Aq = A[quartic]
        comp = np.zeros((Aq.shape[0], 4, 4))
        comp[:, 0, :] = -Aq[:, 1:] / Aq[:, :1]
        comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
        roots[quartic] = np.linalg.eigvals(comp)
    for t in np.flatnonzero(valid & ~quartic):  # a degenerate quartic: rare, a handful at most
        r = np.roots(A[t])
        roots[t, : r.size] = r
    real = np.isfinite(roots) & (np.abs(roots.imag) <= 1e-4 * (1 + np.abs(roots)))
    t_idx, k_idx = np.nonzero(real)
    v = roots[t_idx, k_idx].real
    At = A[t_idx]
    for _ in range(2):  # Newton on the quartic
        p = (((At[:, 0] * v + At[:, 1]) * v + At[:, 2]) * v + At[:, 3]) * v + At[:, 4]
        dp = ((4 * At[:, 0] * v + 3 * At[:, 1]) * v + 2 * At[:, 2]) * v + At[:, 3]
        v = np.where(dp != 0, v - p / np.where(dp != 0, dp, 1.0), v)
    a2, b2, c2 = a2[t_idx], b2[t_idx], c2[t_idx]
    ca, cb, cg, amc = ca[t_idx], cb[t_idx], cg[t_idx], amc[t_idx]
    den = 2 * (cg - v * ca)
    den = np.where(np.abs(den) > 1e-12, den, np.nan)
    u = ((amc - 1) * v**2 - 2 * amc * cb * v + 1 + amc) / den
    q = 1 + v**2 - 2 * v * cb
    ok = (v > 0) & (u > 0) & (q > 0)
    t_idx, u, v, q = t_idx[ok], u[ok], v[ok], q[ok]
    a2, b2, c2, ca, cb, cg = a2[ok], b2[ok], c2[ok], ca[ok], cb[ok], cg[ok]
    s1 = np.sqrt(b2 / q)
    s = np.column_stack([s1, u * s1, v * s1])
    for _ in range(3):  # Newton on the law-of-cosines system
        s1, s2, s3 = s[:, 0], s[:, 1], s[:, 2]
        F = np.column_stack(
            [
                s2**2 + s3**2 - 2 * s2 * s3 * ca - a2,
                s1**2 + s3**2 - 2 * s1 * s3 * cb - b2,
                s1**2 + s2**2 - 2 * s1 * s2 * cg - c2,
            ]
        )
        J = np.zeros((s.shape[0], 3, 3))
        J[:, 0, 1] = 2 * (s2 - s3 * ca)
        J[:, 0, 2] = 2 * (s3 - s2 * ca)
        J[:, 1, 0] = 2 * (s1 - s3 * cb)
        J[:, 1, 2] = 2 * (s3 - s1 * cb)
        J[:, 2, 0] = 2 * (s1 - s2 * cg)
        J[:, 2, 1] = 2 * (s2 - s1 * cg)
        regular = np.abs(np.linalg.det(J)) > 1e-9 * np.abs(J).max(axis=(1, 2)) ** 3
        J[~regular] = np.eye(3)
        F[~regular] = 0.0
        s = s - np.linalg.solve(J, F[..., None])[..., 0]
    keep = np.all(s > 0, axis=1) & np.all(np.isfinite(s), axis=1)
    return s[keep], t_idx[keep]


def _kabsch(q: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotations ``R`` (k, 3, 3) and centres ``X0`` (k, 3) with ``P = X0 + R q``.

    ``q`` (k, 3, 3): a triple of points in image space per candidate; ``P`` (k, 3, 3): the same
    points in object space. SVD solution of Arun, Huang & Blostein, "Least-squares fitting of
    two 3-D point sets", IEEE PAMI 9(5), 1987, with Umeyama's (1991) reflection fix.
    """
    qm = q.mean(axis=1, keepdims=True)
    Pm = P.mean(axis=1, keepdims=True)
    H = np.einsum("kni,knj->kij", q - qm, P - Pm)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    D = np.zeros_like(H)
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = V @ D @ np.swapaxes(U, -1, -2)
    X0 = Pm[:, 0] - np.einsum("kij,kj->ki", R, qm[:, 0])
    return R, X0


def _costs(
    xy: FloatArray,
    X: FloatArray,
    W: FloatArray,
    f: float,
    pp: FloatArray,
    R: FloatArray,
    C: FloatArray,
) -> FloatArray:
    """Weighted cost ``sum W v^2`` of each pose (k,); ``inf`` where a point is behind it."""
    q = np.einsum("kji,knj->kni", R, X[None, :, :] - C[:, None, :])
    w = q[..., 2]
    front = np.all(w < 0, axis=1)
    w = np.where(w < 0, w, -1.0)
    proj = pp - f * q[..., :2] / w[..., None]
    cost = np.sum(W * (xy - proj) ** 2, axis=(1, 2))
    return np.where(front, cost, np.inf)


def _closed_form(
    xy: FloatArray, X: FloatArray, W: FloatArray, f: float, pp: FloatArray, usable: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Candidate poses ``R`` (k, 3, 3), ``X0`` (k, 3) and their costs (k,), best first.

    P3P (:func:`_grunert`) on well-spread triples of the usable points; only poses that see
    every point in front of the camera are returned.
    """
    idx = np.flatnonzero(usable)
    p = np.column_stack([xy - pp, np.full(len(xy), -f)])
    bear = p / np.linalg.norm(p, axis=1, keepdims=True)
    triples = idx[_spread_triples(xy[idx])]
    s, t = _grunert(bear[triples], X[triples])
    q = s[:, :, None] * bear[triples[t]]
    R, C = _kabsch(q, X[triples[t]])
    cost = _costs(xy, X, W, f, pp, R, C)
    order = np.argsort(cost, kind="stable")
    order = order[np.isfinite(cost[order])]
    return R[order], C[order], cost[order]


def _near(R: FloatArray, C: FloatArray, fit: _Fit, scale: float, tol: float) -> bool:
    """True if the pose (R, C) is within ``tol`` of ``fit`` (relative to the point spread)."""
    return bool(
        np.abs(C - fit.position).max() <= tol * scale and np.abs(R - fit.rotation).max() <= tol
    )


def _refine(
    xy: FloatArray,
    X: FloatArray,
    W: FloatArray,
    f: float,
    pp: FloatArray,
    position: FloatArray,
    angles: FloatArray,
    scale: float,
    max_iterations: int,
    tolerance: float,
) -> _Fit:
    """Levenberg-Marquardt on the collinearity equations from one start pose.

    Converged when a step moves the centre by at most ``tolerance * scale`` (m) and every angle
    by at most ``tolerance`` (rad). A step that would put a point behind the camera counts as
    a cost increase.

    Raises
    ------
    DegenerateConfiguration
        The start pose puts a point behind the camera.
    NoConvergence
        Not converged within ``max_iterations``; the message gives the last step.
    """

    def evaluate(pos: FloatArray, ang: FloatArray) -> tuple[float, FloatArray, FloatArray]:
        R = rotation_matrix(ang[0], ang[1], ang[2])
        if np.any((X - pos) @ R[:, 2] >= 0):
            return np.inf, xy, np.zeros((0, 2, 6))
        jac = project_with_jacobians(
            object_xyz=X, position=pos, angles=ang, focal_mm=f, principal_point_mm=pp
        )
        v = xy - jac.image_mm
        return float(np.sum(W * v * v)), v, jac.d_exterior

    pos, ang = position.copy(), angles.copy()
    cost, v, J = evaluate(pos, ang)
    if not np.isfinite(cost):
        raise DegenerateConfiguration("initial: the start pose puts a point behind the camera")
    lam = 1e-6
    step = np.full(6, np.inf)
    for it in range(1, max_iterations + 1):  # noqa: B007 (used after the loop)
        JW = J * W[:, :, None]
        N = np.einsum("nki,nkj->ij", JW, J)
        g = np.einsum("nki,nk->i", JW, v)
        d = np.diag(N).copy()
        d[d <= 0] = 1.0
        try:
            step = np.linalg.solve(N + lam * np.diag(d), g)
        except np.linalg.LinAlgError:
            step = np.full(6, np.inf)
        if not np.all(np.isfinite(step)):
            lam *= 10.0
            continue
        small = bool(
            np.abs(step[:3]).max() <= tolerance * scale and np.abs(step[3:]).max() <= tolerance
        )
        new_cost, new_v, new_J = evaluate(pos + step[:3], ang + step[3:])
        if new_cost <= cost:
            pos, ang, cost, v, J = pos + step[:3], ang + step[3:], new_cost, new_v, new_J
            lam = max(lam / 10.0, 1e-12)
            if small:
                break
        elif small and lam <= 1.0:  # a rounding-level step that no longer lowers the cost
            break
        else:
            lam *= 10.0
    else:
        raise NoConvergence(
            f"resection: no convergence in {max_iterations} iterations (last step: centre "
            f"{np.abs(step[:3]).max():.3g} m, angles {np.abs(step[3:]).max():.3g} rad)"
        )
    R = rotation_matrix(ang[0], ang[1], ang[2])
    return _Fit(position=pos, angles=ang, rotation=R, cost=cost, iterations=it)


def _initial(initial: object) -> tuple[FloatArray, FloatArray]:
    """Validate ``initial = (position (3,), angles (3,))``."""
    if not isinstance(initial, tuple | list) or len(initial) != 2:
        raise ShapeMismatch("initial: expected a pair (position, angles)")
    pos = as_float_array("initial position", initial[0])
    ang = as_float_array("initial angles", initial[1])
    if pos.shape != (3,) or ang.shape != (3,):
        raise ShapeMismatch(
            f"initial: expected shapes (3,) and (3,), got {pos.shape} and {ang.shape}"
        )
    return pos, ang


def resect(
    *,
    image_mm: ArrayLike,
    object_xyz: ArrayLike,
    focal_mm: float,
    principal_point_mm: ArrayLike = (0.0, 0.0),
    initial: tuple[ArrayLike, ArrayLike] | None = None,
    weights: ArrayLike | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
) -> ResectionResult:
    """Exterior orientation of one image from three or more control points.

    Parameters
    ----------
    image_mm : (n, 2)
        Image coordinates x', y' (mm) of the control points, ideal (distortion removed), in the
        image frame of CONVENTIONS.md.
    object_xyz : (n, 3)
        Object coordinates X, Y, Z (m) of the same points, in a Cartesian frame.
    focal_mm : float
        Camera constant f (mm).
    principal_point_mm : (2,)
        Principal point x0, y0 (mm).
    initial : (position (3,), angles (3,)), optional
        Start values: projection centre (m) and omega, phi, kappa (radians). Without them (the
        default) the closed form gives the start (module docstring); with them it is skipped
        (except with three points, where it is run to count the solutions).
    weights : (n,) or (n, 2), optional
        Inverse variances of the image coordinates (1/mm^2); default 1. A zero weight leaves a
        coordinate out of the adjustment (and a point out of the closed form).
    max_iterations : int
        Limit of Levenberg-Marquardt iterations for each refined start.
    tolerance : float
        Convergence: a step of at most ``tolerance`` rad in every angle and at most
        ``tolerance * D`` in the centre, ``D`` the RMS spread of the object points.

    Returns
    -------
    ResectionResult

    Raises
    ------
    ShapeMismatch
        Wrong shapes, ``image_mm`` and ``object_xyz`` of different lengths, a bad ``initial``.
    NonFiniteInput
        NaN or infinity in any input.
    TooFewPoints
        Fewer than 3 points, or fewer than 3 with positive weights in both coordinates.
    DegenerateConfiguration
        Object points coincident or collinear; image points collinear (the points lie in a
        plane through the projection centre); no pose that sees every point in front of the
        camera; a singular normal matrix; gimbal lock (phi = +-90 deg, see
        :func:`.rotation.angles_from_matrix`).
    NoConvergence
        The refinement did not converge; the message gives the last step.

    Notes
    -----
    Every point must lie in front of the camera. With exactly three points (``dof == 0``) the
    solution is in general not unique: every P3P solution in front of the camera is refined,
    the one with the least tilt is returned, ``n_solutions`` counts them and ``ambiguous`` is
    set when there is more than one. ``sigma0`` and ``covariance`` are then NaN;
    ``cofactor`` is still given. With four or more points in general position the solution
    is unique and the candidate with the lowest final cost is returned (ties, which need a
    symmetric configuration, go to the least tilt as well).
    """
    xy = as_points("image_mm", image_mm, 2)
    X_in = as_points("object_xyz", object_xyz, 3)
    n = same_length(image_mm=xy, object_xyz=X_in)
    if n < 3:
        raise TooFewPoints(f"image_mm/object_xyz: {n} points given, at least 3 needed")
    f = positive_scalar("focal_mm", focal_mm)
    pp = as_float_array("principal_point_mm", principal_point_mm)
    if pp.shape != (2,):
        raise ShapeMismatch(f"principal_point_mm: expected shape (2,), got {pp.shape}")
    W = weights_for("weights", weights, n, 2)
    if int(max_iterations) < 1:
        raise ShapeMismatch(f"max_iterations: must be >= 1, got {max_iterations}")
    tol = positive_scalar("tolerance", tolerance)
    start = None if initial is None else _initial(initial)
    usable = np.all(W > 0, axis=1)
    n_usable = int(np.count_nonzero(usable))
    if n_usable < 3:
        raise TooFewPoints(
            f"weights: {n_usable} points with positive weights in both coordinates, "
            "at least 3 needed"
        )
    n_obs = int(np.count_nonzero(W > 0))
    dof = n_obs - 6

    centroid = X_in[usable].mean(axis=0)
    X = X_in - centroid
    _check_spread("object_xyz", X[usable], "")
    _check_spread(
        "image_mm", xy[usable], " (the object points lie in a plane through the projection centre)"
    )
    scale = float(np.sqrt(np.mean(np.sum(X[usable] ** 2, axis=1))))
    tie = _TIE_PER_F * f

    given: list[_Fit] = []
    if start is not None:
        given.append(
            _refine(xy, X, W, f, pp, start[0] - centroid, start[1], scale, int(max_iterations), tol)
        )
    closed: list[_Fit] = []
    if start is None or dof == 0:
        Rc, Cc, cost_c = _closed_form(xy, X, W, f, pp, usable)
        if Rc.shape[0] == 0 and start is None:
            raise DegenerateConfiguration(
                "image_mm/object_xyz: the closed form found no pose that sees every point in "
                "front of the camera"
            )
        floor = n_obs * tie**2
        error: NoConvergence | DegenerateConfiguration | None = None
        for i in range(Rc.shape[0]):
            known = given + closed
            best_cost = min(fi.cost for fi in known) if known else np.inf
            if len(closed) == _MAX_REFINED or cost_c[i] > _REFINE_FACTOR * best_cost + floor:
                break  # the candidates are sorted by cost: the rest are worse still
            if any(_near(Rc[i], Cc[i], fi, scale, _NEAR) for fi in known):
                continue
            try:
                ang0 = np.array(angles_from_matrix(Rc[i]))
                closed.append(
                    _refine(xy, X, W, f, pp, Cc[i], ang0, scale, int(max_iterations), tol)
                )
            except (NoConvergence, DegenerateConfiguration) as exc:
                error = exc
        if start is None and not closed:
            assert error is not None
            raise error

    pool = given + closed
    rms = np.sqrt(np.array([fi.cost for fi in pool]) / n_obs)
    if start is not None:
        best = given[0]
        rms_best = float(rms[0])
    else:
        tied = np.flatnonzero(rms <= rms.min() + tie)
        tilts = _tilt(np.array([pool[i].rotation for i in tied]))
        best = pool[int(tied[np.argmin(tilts)])]
        rms_best = float(rms.min())
    distinct: list[_Fit] = []
    for fi, r in zip(pool, rms, strict=True):
        if r <= rms_best + tie and not any(
            _near(fi.rotation, fi.position, o, scale, _SAME) for o in distinct
        ):
            distinct.append(fi)
    n_solutions = max(1, len(distinct))

    R = best.rotation
    angles = np.array(angles_from_matrix(R))
    jac = project_with_jacobians(
        object_xyz=X, position=best.position, angles=angles, focal_mm=f, principal_point_mm=pp
    )
    v = xy - jac.image_mm
    J = jac.d_exterior
    N = np.einsum("nki,nkj->ij", J * W[:, :, None], J)
    d = np.sqrt(np.diag(N))
    if np.any(d == 0) or np.linalg.cond(N / np.outer(d, d)) > 1e12:
        raise DegenerateConfiguration(
            "image_mm/object_xyz: the normal matrix is singular (the points do not determine "
            "the exterior orientation)"
        )
    Q = np.linalg.inv(N)
    Q = 0.5 * (Q + Q.T)
    vpv = float(np.sum(W * v * v))
    if dof > 0:
        sigma0 = float(np.sqrt(vpv / dof))
        cov = sigma0**2 * Q
    else:
        sigma0 = float("nan")
        cov = np.full((6, 6), np.nan)
    return ResectionResult(
        position=readonly(best.position + centroid),
        rotation=readonly(R),
        angles=readonly(angles),
        residuals=readonly(v),
        sigma0=sigma0,
        dof=dof,
        cofactor=readonly(Q),
        covariance=readonly(cov),
        iterations=best.iterations,
        ambiguous=n_solutions > 1,
        n_solutions=n_solutions,
    )
