"""The spatial similarity (7-parameter Helmert) transformation, fitted by weighted least squares.

``target = translation + scale * rotation @ source`` (CONVENTIONS.md, Transforms, "Space"): the
absolute orientation of a photogrammetric model (source, model coordinates, any scale) into the
object frame (target, metres). ``rotation`` is a proper rotation matrix mapping source axes to
target axes; its angles are the omega, phi, kappa of :mod:`.rotation`
(``rotation = Rx(omega) Ry(phi) Rz(kappa)``, CONVENTIONS.md, Rotation).

Estimation:

1. Both point sets are centred and scaled to RMS distance 1 (object coordinates may be 1e6 m
   large, model scales anywhere in 1e-3 .. 1e4): the fit runs on these and is mapped back
   exactly, the covariance through the Jacobian of that map.
2. Closed-form start: the weighted form of Umeyama, "Least-squares estimation of transformation
   parameters between two point patterns", IEEE PAMI 13(4), 1991, eqs. (34)-(42) (Horn, JOSA A
   4(4), 1987, with the reflection guard), on the points whose three coordinates all have a
   positive weight (per-point weight: the mean of the three). It is the exact least-squares
   minimum when every point's weights are isotropic. When fewer than three such points span
   the rotation (height-only and planimetric control, e.g. 2 full + 1 height point), the start
   is the plane similarity of the planimetric points followed by the tilt and height shift
   from the height points (linearised), which assumes a roughly levelled model, as relative
   orientation delivers: in seeded trials (5-10 points, 2 cm noise) it reached the true
   solution in all cases up to 45 deg tilt, 98 % at 60 deg, about half at 80 deg. Minimal
   layouts of partial control (``dof == 0``, e.g. 2 full + 1 height point) can have more
   than one exact solution (the height point fixes the rotation about the line through the
   full points up to two roots); the fit returns the one nearest to the levelled start.
   With ``up`` (the model's approximate vertical, e.g. the mean of the images' +z' axes) the
   model is first turned so that ``up`` is vertical (Rodrigues), so that the levelled start
   holds for a model in any orientation (an SfM model is oriented arbitrarily); with heights
   at only 1 or 2 points that start takes its tilt from ``up`` alone.
3. Gauss-Newton on the target residuals with the weights per coordinate (Mikhail, Bethel,
   McGlone, "Introduction to Modern Photogrammetry", App. B and sec. 11.4), the rotation
   updated multiplicatively ``R <- R(d_omega, d_phi, d_kappa) R`` so that there is no gimbal
   lock in the iteration; step halving while the cost rises, and a quadratic line search
   along the step where a weakly determined direction (planimetric control with few heights)
   makes the full step oscillate. It stops when the step is at the rounding level or below a
   millionth of every parameter's a-priori standard deviation.

A weight of 0 removes that target coordinate from the fit (its value must still be finite; it is
used nowhere, neither in the centroid nor in the start). Statistics: ``dof`` = number of target
coordinates with a positive weight minus 7 (``3 n - 7`` for positive weights),
``sigma0 = sqrt(v'Pv / dof)``, the covariance ``sigma0**2 (J'PJ)^-1``; with ``dof == 0``
``sigma0`` is ``None`` and the covariance is the cofactor matrix (a-priori ``sigma0 = 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._validate import (
    FloatArray,
    as_float_array,
    as_points,
    positive_scalar,
    readonly,
    same_length,
    weights_for,
)
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints
from .rotation import (
    _check_rotation,
    angles_from_matrix,
    rotation_derivatives,
    rotation_matrix,
    skew,
)
from .transforms2d import _weighted_lstsq

__all__ = ["PARAM_NAMES", "Similarity3D", "Similarity3DFit", "fit_similarity3d"]

#: Order of :attr:`Similarity3D.params` and of the rows of :attr:`Similarity3DFit.covariance`
#: (translation in target units, angles in radians, scale unitless).
PARAM_NAMES: tuple[str, ...] = ("tx", "ty", "tz", "omega", "phi", "kappa", "scale")

#: Order of :attr:`Similarity3DFit.covariance_small_rotation`: ``d`` is a small rotation about
#: the target axes, ``R_true = R(d_x, d_y, d_z) R_estimated`` (no singularity anywhere).
SMALL_ROTATION_NAMES: tuple[str, ...] = ("tx", "ty", "tz", "dx", "dy", "dz", "scale")

_DEGENERATE = 1e-6
_STEP_TOL = 1e-12
_NAMES_N = ("tx", "ty", "tz", "rotation x", "rotation y", "rotation z", "scale")


def _vee(S: FloatArray) -> FloatArray:
    """Vector of a (near) skew-symmetric matrix, the inverse of :func:`.rotation.skew`."""
    v: FloatArray = 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])
    return v


@dataclass(frozen=True, eq=False, init=False)
class Similarity3D:
    """A spatial similarity ``X = translation + scale * rotation @ x``.

    Raises
    ------
    ShapeMismatch
        ``rotation`` not a proper 3 x 3 rotation, ``translation`` not of shape ``(3,)``, or
        ``scale`` not > 0.
    NonFiniteInput
        NaN or infinity.
    """

    scale: float
    rotation: FloatArray
    translation: FloatArray

    def __init__(self, *, scale: float, rotation: ArrayLike, translation: ArrayLike) -> None:
        object.__setattr__(self, "scale", positive_scalar("scale", scale))
        R = _check_rotation("rotation", rotation)
        if R.shape != (3, 3):
            raise ShapeMismatch(f"rotation: expected shape (3, 3), got {R.shape}")
        t = as_float_array("translation", translation)
        if t.shape != (3,):
            raise ShapeMismatch(f"translation: expected shape (3,), got {t.shape}")
        object.__setattr__(self, "rotation", readonly(R))
        object.__setattr__(self, "translation", readonly(t))

    @classmethod
    def from_params(cls, params: ArrayLike) -> Similarity3D:
        """From ``(tx, ty, tz, omega, phi, kappa, scale)`` (angles in radians)."""
        p = as_float_array("params", params)
        if p.shape != (7,):
            raise ShapeMismatch(f"params: expected 7 values {PARAM_NAMES}, got shape {p.shape}")
        return cls(scale=float(p[6]), rotation=rotation_matrix(p[3], p[4], p[5]), translation=p[:3])

    @property
    def angles(self) -> FloatArray:
        """``(omega, phi, kappa)`` of :attr:`rotation` in radians.

        Raises :class:`DegenerateConfiguration` at gimbal lock (phi = +-90 deg).
        """
        return readonly(np.array([float(a) for a in angles_from_matrix(self.rotation)]))

    @property
    def params(self) -> FloatArray:
        """``(tx, ty, tz, omega, phi, kappa, scale)``, the order of the covariance."""
        return readonly(np.concatenate([self.translation, self.angles, [self.scale]]))

    @property
    def matrix(self) -> FloatArray:
        """The 3 x 4 matrix ``[scale * rotation | translation]``."""
        return readonly(np.hstack([self.scale * self.rotation, self.translation[:, None]]))

    def apply(self, points: ArrayLike) -> FloatArray:
        """``translation + scale * rotation @ x`` for points ``(n, 3)``."""
        x = as_points("points", points, 3)
        out: FloatArray = self.translation + self.scale * (x @ self.rotation.T)
        return out

    def apply_inverse(self, points: ArrayLike) -> FloatArray:
        """``rotation.T @ (X - translation) / scale`` for points ``(n, 3)``."""
        X = as_points("points", points, 3)
        out: FloatArray = ((X - self.translation) @ self.rotation) / self.scale
        return out

    def inverse(self) -> Similarity3D:
        """The inverse similarity: scale ``1/s``, rotation ``R^T``, translation ``-R^T t / s``."""
        Rt = self.rotation.T
        return Similarity3D(
            scale=1.0 / self.scale, rotation=Rt, translation=-(Rt @ self.translation) / self.scale
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Similarity3DFit:
    """A fitted spatial similarity with its residuals and precision.

    Attributes
    ----------
    transform : Similarity3D
        The estimate (``scale``, ``rotation``, ``translation``, ``apply``, ``inverse`` delegate).
    residuals : (n, 3)
        ``target - apply(source)`` in target units (also for coordinates of weight 0).
    weights : (n, 3)
        The per-coordinate weights used.
    dof : int
        Target coordinates with a positive weight minus 7.
    sigma0 : float or None
        ``sqrt(v'Pv / dof)``; ``None`` when ``dof == 0``.
    cofactor_small_rotation : (7, 7)
        ``(J'PJ)^-1`` in the order :data:`SMALL_ROTATION_NAMES`.
    covariance_small_rotation : (7, 7)
        ``sigma0**2`` times it (the cofactor itself when ``dof == 0``). Defined also at gimbal
        lock, where :attr:`covariance` (in omega, phi, kappa) is not.
    iterations : int
        Gauss-Newton iterations.
    """

    transform: Similarity3D
    residuals: FloatArray
    weights: FloatArray
    dof: int
    sigma0: float | None
    cofactor_small_rotation: FloatArray
    covariance_small_rotation: FloatArray
    iterations: int

    @property
    def scale(self) -> float:
        """Estimated scale."""
        return self.transform.scale

    @property
    def rotation(self) -> FloatArray:
        """Estimated rotation (source axes -> target axes)."""
        return self.transform.rotation

    @property
    def translation(self) -> FloatArray:
        """Estimated translation (target units)."""
        return self.transform.translation

    @property
    def angles(self) -> FloatArray:
        """``(omega, phi, kappa)`` of the rotation, radians (raises at gimbal lock)."""
        return self.transform.angles

    @property
    def params(self) -> FloatArray:
        """``(tx, ty, tz, omega, phi, kappa, scale)`` (raises at gimbal lock)."""
        return self.transform.params

    def _to_angles(self) -> FloatArray:
        """Jacobian of ``(t, omega, phi, kappa, s)`` by ``(t, d, s)`` at the estimate.

        With ``dR = [d]x R``, ``d = sum_a vee(dR/da R^T) da = K da`` (``a`` = omega, phi,
        kappa), so ``da = K^-1 d``.
        """
        omega, phi, kappa = self.angles
        K = np.stack(
            [_vee(D @ self.rotation.T) for D in rotation_derivatives(omega, phi, kappa)], axis=1
        )
        G = np.eye(7)
        G[3:6, 3:6] = np.linalg.inv(K)
        return G

    @property
    def covariance(self) -> FloatArray:
        """Covariance ``(7, 7)`` of :attr:`params` (tx, ty, tz, omega, phi, kappa, scale).

        Raises :class:`DegenerateConfiguration` at gimbal lock (phi = +-90 deg); use
        :attr:`covariance_small_rotation` there.
        """
        G = self._to_angles()
        return readonly(G @ self.covariance_small_rotation @ G.T)

    @property
    def cofactor(self) -> FloatArray:
        """Cofactor matrix ``(J'PJ)^-1`` of :attr:`params` (raises at gimbal lock)."""
        G = self._to_angles()
        return readonly(G @ self.cofactor_small_rotation @ G.T)

    @property
    def param_std(self) -> FloatArray:
        """Standard deviations of :attr:`params` (raises at gimbal lock)."""
        return readonly(np.sqrt(np.diag(self.covariance)))

    def apply(self, points: ArrayLike) -> FloatArray:
        """Transform source-frame points ``(n, 3)`` into the target frame."""
        return self.transform.apply(points)

    def apply_inverse(self, points: ArrayLike) -> FloatArray:
        """Transform target-frame points ``(n, 3)`` into the source frame."""
        return self.transform.apply_inverse(points)

    def inverse(self) -> Similarity3D:
        """The inverse of the estimate."""
        return self.transform.inverse()


# -- fitting ----------------------------------------------------------------------------------


def _spans_rotation(x: FloatArray) -> bool:
    """Whether points ``(m, 3)`` are at least 3 and not collinear (relative threshold)."""
    if x.shape[0] < 3:
        return False
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    return bool(sv[1] > _DEGENERATE * sv[0])


def _umeyama(xs: FloatArray, xt: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Weighted Umeyama (1991), eqs. (34)-(42): ``(t, R, s)`` minimising ``sum w |y - t - sRx|²``.

    The exact weighted least-squares solution for isotropic per-point weights ``w``.
    """
    sw = w.sum()
    ms = w @ xs / sw
    mt = w @ xt / sw
    a, b = xs - ms, xt - mt
    Sigma = (b * w[:, None]).T @ a / sw
    U, D, Vt = np.linalg.svd(Sigma)
    if D[1] <= _DEGENERATE * D[0]:
        raise DegenerateConfiguration(
            "target: the points are collinear (or coincide); the rotation about their line "
            "is undetermined"
        )
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt
    var_s = float(w @ np.sum(a * a, axis=1)) / sw
    s = float(np.sum(D * np.diag(S))) / var_s
    return mt - s * (R @ ms), R, s


def _rotation_to_z(up: FloatArray) -> FloatArray:
    """The rotation that takes the direction ``up`` to +Z (Rodrigues' formula about
    ``up x e_z``; a half turn about X when ``up`` points down)."""
    n = float(np.linalg.norm(up))
    if not n > 0:
        raise ShapeMismatch("up: must be a non-zero vector")
    u = up / n
    ez = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, ez)
    s, c = float(np.linalg.norm(axis)), float(u @ ez)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = skew((axis / s)[None, :])[0]
    out: FloatArray = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    return out


def _levelled_start(
    xs: FloatArray, xt: FloatArray, W: FloatArray, *, allow_untilted: bool = False
) -> tuple[FloatArray, FloatArray, float] | None:
    """Start from planimetric and height control, assuming a roughly levelled model.

    Plane similarity of the points with weighted X and Y (the complex-number form of the
    least-squares plane similarity), then with ``q = Rz(kappa) x`` the linearised height
    equations ``Z - s q_z = tz + s (a q_y - b q_x)`` for the tilt ``(a, b)`` about x and y.
    Returns ``None`` when the control cannot support it.
    """
    plan = (W[:, 0] > 0) & (W[:, 1] > 0)
    height = W[:, 2] > 0
    n_height = np.count_nonzero(height)
    if np.count_nonzero(plan) < 2 or n_height < (1 if allow_untilted else 3):
        return None
    w = np.minimum(W[plan, 0], W[plan, 1])
    z = xs[plan, 0] + 1j * xs[plan, 1]
    Z = xt[plan, 0] + 1j * xt[plan, 1]
    mz, mZ = (w @ z) / w.sum(), (w @ Z) / w.sum()
    dz = z - mz
    denom = float(w @ np.abs(dz) ** 2)
    if denom <= 0.0:
        return None
    m = complex((w * (Z - mZ)) @ np.conj(dz)) / denom
    s, kappa = abs(m), float(np.angle(m))
    if s == 0.0:
        return None
    t_xy = mZ - m * mz
    Rz = rotation_matrix(0.0, 0.0, kappa)
    q = xs[height] @ Rz.T
    wz = np.sqrt(W[height, 2])
    if n_height < 3:  # no tilt from the heights: the given up direction, height shift only
        tz = float(wz**2 @ (xt[height, 2] - s * q[:, 2]) / (wz @ wz))
        return np.array([t_xy.real, t_xy.imag, tz]), Rz, s
    A = np.stack([np.ones(q.shape[0]), s * q[:, 1], -s * q[:, 0]], axis=1) * wz[:, None]
    rhs = (xt[height, 2] - s * q[:, 2]) * wz
    sol, _, rank, _ = np.linalg.lstsq(A, rhs, rcond=None)
    if rank < 3:
        return None
    R = rotation_matrix(sol[1], sol[2], 0.0) @ Rz
    return np.array([t_xy.real, t_xy.imag, sol[0]]), R, s


def fit_similarity3d(
    *,
    source: ArrayLike,
    target: ArrayLike,
    weights: ArrayLike | None = None,
    max_iterations: int = 50,
    up: ArrayLike | None = None,
) -> Similarity3DFit:
    """Fit ``target ~ translation + scale * rotation @ source`` by weighted least squares.

    Parameters
    ----------
    source : (n, 3)
        Points in the source frame (e.g. model coordinates).
    target : (n, 3)
        The same points in the target frame (e.g. object coordinates, m).
    weights : (n,) or (n, 3), optional
        Inverse variances of the target coordinates, per point or per coordinate (default 1).
        A height-only control point has ``(0, 0, w)``, a planimetric one ``(w, w, 0)``.
    max_iterations : int
        Limit of the Gauss-Newton iterations.
    up : (3,), optional
        A source-frame direction that is roughly the target's +Z (e.g. from the model's
        projection centres towards the sky, for an aerial block). With it the start for
        partial control (too few points with all three coordinates) rotates the source so
        that ``up`` is vertical before the levelled start, so that it works for a model in
        any orientation; with heights at fewer than 3 points the tilt of that start is
        taken from ``up`` alone (then iterated). Without it the model is assumed levelled.

    Returns
    -------
    Similarity3DFit

    Raises
    ------
    ShapeMismatch
        Arrays of the wrong shape or different lengths, negative weights.
    NonFiniteInput
        NaN or infinity in an input.
    TooFewPoints
        Fewer than 3 points with a positive weight, or fewer than 7 weighted coordinates.
    DegenerateConfiguration
        Coincident or collinear source points, coincident or collinear target points, a target
        axis without any weighted coordinate, or weights that leave a parameter undetermined.
    NoConvergence
        Gauss-Newton did not converge within ``max_iterations``.

    Notes
    -----
    Method and sources: module docstring.
    """
    if max_iterations < 1:
        raise ShapeMismatch(f"max_iterations: must be >= 1, got {max_iterations}")
    xs = as_points("source", source, 3)
    xt = as_points("target", target, 3)
    n = same_length(source=xs, target=xt)
    W = weights_for("weights", weights, n, 3)
    used = W.max(axis=1) > 0
    n_used = int(np.count_nonzero(used))
    if n_used < 3:
        raise TooFewPoints(
            f"source/target: {n_used} point(s) with a positive weight ({n} given); "
            "a spatial similarity needs at least 3"
        )
    n_obs = int(np.count_nonzero(W > 0))
    if n_obs < 7:
        raise TooFewPoints(
            f"weights: {n_obs} target coordinates with a positive weight; a spatial similarity "
            "has 7 parameters"
        )
    for j, axis in enumerate("XYZ"):
        if not np.any(W[:, j] > 0):
            raise DegenerateConfiguration(
                f"weights: no target {axis} coordinate has a positive weight; "
                f"the shift along {axis} is undetermined"
            )

    # Centre and scale both sets (RMS distance 1); target statistics only from weighted values.
    cs = xs[used].mean(axis=0)
    rms_s = float(np.sqrt(np.mean(np.sum((xs[used] - cs) ** 2, axis=1))))
    if rms_s <= 1e-12 * float(np.abs(xs[used]).max()):
        raise DegenerateConfiguration("source: all points (with a positive weight) coincide")
    if not _spans_rotation(xs[used]):
        raise DegenerateConfiguration(
            "source: the points are collinear; the rotation about their line is undetermined"
        )
    sw_axis = W.sum(axis=0)
    ct = (W * xt).sum(axis=0) / sw_axis
    rms_t = float(np.sqrt(3.0 * np.sum(W * (xt - ct) ** 2) / sw_axis.sum()))
    if rms_t <= 1e-12 * float(np.abs(xt[W > 0]).max()):
        raise DegenerateConfiguration("target: all points (with a positive weight) coincide")
    ks, kt = 1.0 / rms_s, 1.0 / rms_t
    xs_n = (xs - cs) * ks
    xt_n = (xt - ct) * kt

    full = np.all(W > 0, axis=1)
    start: tuple[FloatArray, FloatArray, float] | None = None
    if _spans_rotation(xs_n[full]):
        try:
            start = _umeyama(xs_n[full], xt_n[full], W[full].mean(axis=1))
        except DegenerateConfiguration:
            if np.all(full):
                raise
    if start is None:
        if up is not None:
            R0 = _rotation_to_z(as_float_array("up", up).reshape(3))
            got = _levelled_start(xs_n @ R0.T, xt_n, W, allow_untilted=True)
            if got is not None:
                start = (got[0], got[1] @ R0, got[2])
        else:
            start = _levelled_start(xs_n, xt_n, W)
    if start is None:
        raise DegenerateConfiguration(
            "weights: no start possible; need 3 non-collinear points with all three "
            "coordinates weighted, or 2 planimetric and 3 height points (not collinear in plan)"
        )
    t, R, s = start
    sqw = np.sqrt(W)
    what = "spatial similarity fit"

    def residual(t: FloatArray, R: FloatArray, s: float) -> FloatArray:
        v: FloatArray = xt_n - t - s * (xs_n @ R.T)
        return v

    def design(t: FloatArray, R: FloatArray, s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``A = sqrt(P) J`` (3n, 7) of the model by ``(t, d, s)``, ``b = sqrt(P) v`` and ``J``."""
        Rx = xs_n @ R.T
        J = np.empty((n, 3, 7))
        J[:, :, :3] = np.eye(3)
        J[:, :, 3:6] = -s * skew(Rx)  # d(s [d]x R x)/dd = -s [R x]x
        J[:, :, 6] = Rx
        A = (sqw[:, :, None] * J).reshape(3 * n, 7)
        b = (sqw * residual(t, R, s)).ravel()
        return A, b, J

    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007
        A, b, J = design(t, R, s)
        cost = float(b @ b)
        dp, Qstep = _weighted_lstsq(A, b, _NAMES_N, what)
        # Largest change of a modelled coordinate (normalised units, O(1)): converged when it
        # is at the rounding level, or when every parameter's step is below a millionth of
        # its own a-priori standard deviation (a weakly determined direction, whose step
        # rounding keeps above the first level, is then statistically still).
        converged = float(np.abs(J @ dp).max()) <= _STEP_TOL or bool(
            np.all(np.abs(dp) <= 1e-6 * np.sqrt(np.abs(np.diag(Qstep))))
        )
        step = 1.0
        for _ in range(40):
            t_new = t + step * dp[:3]
            R_new = rotation_matrix(*(step * dp[3:6])) @ R
            s_new = s + step * dp[6]
            if converged:
                break
            b_new = sqw * residual(t_new, R_new, s_new)
            if s_new > 0 and float(np.sum(b_new**2)) <= cost * (1.0 + 1e-10):
                break
            step *= 0.5
        else:
            raise NoConvergence(f"{what}: Gauss-Newton found no step that lowers the cost")
        if step == 1.0 and not converged:
            # Along a weakly determined direction (e.g. the tilt of planimetric control with
            # few heights) the neglected second-order term is as large as J'PJ and the full
            # Gauss-Newton step over- or undershoots (oscillating or crawling). A parabola
            # through the cost at steps 0, 1/2 and 1 gives the step to the minimum along dp
            # (Nocedal & Wright, "Numerical Optimization", 2nd ed., sec. 3.5, quadratic
            # interpolation), taken when it lowers the cost further.
            def cost_at(
                a: float, t: FloatArray = t, R: FloatArray = R, s: float = s, dp: FloatArray = dp
            ) -> tuple[float, FloatArray, FloatArray, float]:
                t_a = t + a * dp[:3]
                R_a = rotation_matrix(*(a * dp[3:6])) @ R
                s_a = s + a * dp[6]
                return float(np.sum((sqw * residual(t_a, R_a, s_a)) ** 2)), t_a, R_a, s_a

            c1 = float(np.sum(b_new**2))
            ch = cost_at(0.5)[0]
            curv = 2.0 * (c1 - 2.0 * ch + cost)  # c(a) = cost + g a + curv a^2
            if curv > 0:
                a_star = float(np.clip((3.0 * cost + c1 - 4.0 * ch) / (2.0 * curv), 0.05, 8.0))
                c_star, t_a, R_a, s_a = cost_at(a_star)
                if s_a > 0 and c_star < min(c1, ch):
                    t_new, R_new, s_new = t_a, R_a, s_a
        t, R, s = t_new, R_new, s_new
        if converged:
            break
    if not converged:
        raise NoConvergence(f"{what}: no convergence in {max_iterations} Gauss-Newton iterations")
    # Re-orthonormalise R against accumulated rounding (polar factor).
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt

    A, b, _ = design(t, R, s)
    _, Qn = _weighted_lstsq(A, b, _NAMES_N, what)
    # Back to the input frames: scale = s ks / kt, translation = ct + t / kt - scale R cs.
    scale = s * ks / kt
    Rcs = R @ cs
    translation = ct + t / kt - scale * Rcs
    G = np.zeros((7, 7))
    G[:3, :3] = np.eye(3) / kt
    G[:3, 3:6] = scale * skew(Rcs)  # -scale d(R cs)/dd = scale [R cs]x
    G[:3, 6] = -(ks / kt) * Rcs
    G[3:6, 3:6] = np.eye(3)
    G[6, 6] = ks / kt
    # Residuals in target units are v_n / kt, so (J'PJ)^-1 = kt^2 (J_n' P J_n)^-1.
    cofactor = G @ (kt**2 * Qn) @ G.T
    cofactor = 0.5 * (cofactor + cofactor.T)
    transform = Similarity3D(scale=scale, rotation=R, translation=translation)
    residuals = xt - transform.apply(xs)
    dof = n_obs - 7
    vpv = float(np.sum(W * residuals**2))
    sigma0 = float(np.sqrt(vpv / dof)) if dof > 0 else None
    covariance = cofactor * (sigma0**2 if sigma0 is not None else 1.0)
    return Similarity3DFit(
        transform=transform,
        residuals=readonly(residuals),
        weights=readonly(W),
        dof=dof,
        sigma0=sigma0,
        cofactor_small_rotation=readonly(cofactor),
        covariance_small_rotation=readonly(covariance),
        iterations=iterations,
    )
