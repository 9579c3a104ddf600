"""Plane transformations (transformace v rovině) fitted by weighted least squares.

Four kinds, from the seed (section "Transformace", CONVENTIONS.md, Transforms), each written as
a 3 x 3 homogeneous matrix ``M`` with ``(x', y', w') = M (x, y, 1)`` and ``x' / w'``, ``y' / w'``
the transformed point. Parameters (the order of :attr:`Transform2D.params`):

============ =========================================== ===========================================
kind         params                                      model
============ =========================================== ===========================================
congruent    ``(tx, ty, rotation)``                      ``x' = x cos r - y sin r + tx``,
(shodnostní) rotation in radians, counter-clockwise      ``y' = x sin r + y cos r + ty``
similarity   ``(a, b, tx, ty)``;                         ``x' = a x - b y + tx``,
(podobnostní) ``a = m cos r``, ``b = m sin r``           ``y' = b x + a y + ty``
affine       ``(a11, a12, tx, a21, a22, ty)``            ``x' = a11 x + a12 y + tx``,
(afinní)     (the rows of OpenCV's 2 x 3 matrix)         ``y' = a21 x + a22 y + ty``
projective   ``(h11, h12, h13, h21, h22, h23, h31, h32)`` ``x' = (h11 x + h12 y + h13) / d``,
(kolineární) ``h33 = 1``; the rows of the homography     ``y' = (h21 x + h22 y + h23) / d``,
                                                         ``d = h31 x + h32 y + 1``
============ =========================================== ===========================================

Minimum points: 2, 2, 3, 4. The affine decomposition (:attr:`Transform2D.scale_x`, ...) follows
Luhmann, Robson, Kyle, Boehm, "Close-Range Photogrammetry and 3D Imaging" (2nd ed., sec.
2.2.1.2): the image of the x axis has length ``scale_x`` and direction ``rotation``, the image of
the y axis has length ``|scale_y|`` and is turned ``shear`` further than a right angle::

    a11 = scale_x cos(rotation)     a12 = -scale_y sin(rotation + shear)
    a21 = scale_x sin(rotation)     a22 =  scale_y cos(rotation + shear)

``scale_y`` carries the sign of ``det A``: it is negative for a reflection, e.g. scanner pixels
(rows down) to image coordinates (y up), so that ``shear`` stays a small angle there too.

Estimation (Mikhail, Bethel, McGlone, "Introduction to Modern Photogrammetry", sec. B.5 and
App. B, for the least-squares statistics; Hartley & Zisserman, "Multiple View Geometry", 2nd ed.,
sec. 4.4 for the normalisation and the DLT, sec. 4.2.6 for the target-space ("transfer")
error). The residuals are those of the target coordinates, ``v = target - M(source)``, and the
fit minimises ``v' P v`` with ``P`` the weights (inverse variances of the target coordinates):

- The coordinates are first centred and scaled (Hartley normalisation: centroid 0, RMS distance
  ``sqrt 2``; for the congruent kind source and target share one scale so that the kind is
  kept). The fit runs in these coordinates and the result and its covariance are mapped back
  exactly (the parameter covariance through the Jacobian of that map).
- similarity, affine: linear, solved in closed form (one weighted least-squares solve by SVD).
- congruent: weighted Procrustes (Kanatani 1994, "Analysis of 3-D rotation fitting"; in the
  plane, the rotation angle of the weighted cross-covariance), which is the exact least-squares
  minimum for isotropic weights (``wx == wy`` for every point); otherwise refined by
  Gauss-Newton.
- projective: the normalised DLT (Hartley & Zisserman, alg. 4.2) as start, then Gauss-Newton on
  the target-space residuals (the maximum-likelihood estimate for noise in the target only).

Statistics: ``dof`` is the number of target coordinates with a positive weight minus the number
of parameters (``2 n - u`` for positive weights), ``sigma0 = sqrt(v'Pv / dof)``, the cofactor
matrix ``(J'PJ)^-1`` and the covariance ``sigma0**2 (J'PJ)^-1``. With ``dof == 0`` (a minimal
configuration, the fit is exact) ``sigma0`` is ``None`` and :attr:`Transform2DFit.covariance` is
the cofactor matrix, i.e. the a-priori unit weight ``sigma0 = 1``: the weights are then taken as
the true inverse variances.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import FloatArray, as_float_array, as_points, readonly, same_length, weights_for
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints

__all__ = [
    "KINDS",
    "MIN_POINTS",
    "PARAM_NAMES",
    "Transform2D",
    "Transform2DFit",
    "TransformKind",
    "fit_transform2d",
]

TransformKind = Literal["congruent", "similarity", "affine", "projective"]

#: The supported kinds, from the fewest parameters to the most.
KINDS: tuple[TransformKind, ...] = ("congruent", "similarity", "affine", "projective")

#: Names of the parameters of each kind, in the order of :attr:`Transform2D.params`.
PARAM_NAMES: dict[str, tuple[str, ...]] = {
    "congruent": ("tx", "ty", "rotation"),
    "similarity": ("a", "b", "tx", "ty"),
    "affine": ("a11", "a12", "tx", "a21", "a22", "ty"),
    "projective": ("h11", "h12", "h13", "h21", "h22", "h23", "h31", "h32"),
}

#: Minimum number of points of each kind.
MIN_POINTS: dict[str, int] = {"congruent": 2, "similarity": 2, "affine": 3, "projective": 4}

#: Relative threshold below which a layout is called degenerate: the sine of the angle of three
#: points, the ratio of the singular values of a point cloud, of the column-scaled design matrix.
_DEGENERATE = 1e-6
#: Gauss-Newton stops when no modelled coordinate moves more than this (normalised units).
_STEP_TOL = 1e-12

# Entries of M that each parameter of the linear kinds occupies (row, col).
_AFFINE_POS = ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2))
_PROJECTIVE_POS = _AFFINE_POS + ((2, 0), (2, 1))


def _check_kind(kind: object) -> TransformKind:
    if not isinstance(kind, str) or kind not in KINDS:
        raise ShapeMismatch(
            f"kind: unknown transform kind {kind!r}; expected one of {', '.join(KINDS)}"
        )
    return kind


def _matrix(kind: str, p: FloatArray) -> FloatArray:
    """Homogeneous 3 x 3 matrix of the parameters ``p`` (see the module docstring)."""
    M = np.eye(3)
    if kind == "congruent":
        c, s = np.cos(p[2]), np.sin(p[2])
        M[:2] = [[c, -s, p[0]], [s, c, p[1]]]
    elif kind == "similarity":
        M[:2] = [[p[0], -p[1], p[2]], [p[1], p[0], p[3]]]
    elif kind == "affine":
        M[:2] = p.reshape(2, 3)
    else:
        M.flat[:8] = p
    return M


def _dmatrix(kind: str, p: FloatArray) -> FloatArray:
    """Derivatives ``dM/dp_k`` of :func:`_matrix`, shape ``(u, 3, 3)``."""
    if kind == "congruent":
        D = np.zeros((3, 3, 3))
        D[0, 0, 2] = D[1, 1, 2] = 1.0
        c, s = np.cos(p[2]), np.sin(p[2])
        D[2, :2, :2] = [[-s, -c], [c, -s]]
        return D
    if kind == "similarity":
        D = np.zeros((4, 3, 3))
        D[0, 0, 0] = D[0, 1, 1] = 1.0
        D[1, 0, 1], D[1, 1, 0] = -1.0, 1.0
        D[2, 0, 2] = D[3, 1, 2] = 1.0
        return D
    pos = _AFFINE_POS if kind == "affine" else _PROJECTIVE_POS
    D = np.zeros((len(pos), 3, 3))
    for k, (i, j) in enumerate(pos):
        D[k, i, j] = 1.0
    return D


def _params_from_matrix(kind: str, M: FloatArray) -> FloatArray:
    """Parameters of a matrix of the given kind (the inverse of :func:`_matrix`)."""
    if kind == "congruent":
        return np.array([M[0, 2], M[1, 2], np.arctan2(M[1, 0], M[0, 0])])
    if kind == "similarity":
        return np.array([M[0, 0], M[1, 0], M[0, 2], M[1, 2]])
    if kind == "affine":
        return np.array(M[:2].ravel())
    if M[2, 2] == 0.0 or not np.isfinite(M).all():
        raise DegenerateConfiguration(
            "projective: the point (0, 0) maps to infinity, so the transform cannot be written "
            "with h33 = 1"
        )
    return np.array((M / M[2, 2]).ravel()[:8])


def _params_differential(kind: str, M: FloatArray, dM: FloatArray) -> FloatArray:
    """Differentials of :func:`_params_from_matrix` at ``M`` for ``k`` changes ``dM (k, 3, 3)``.

    Returns ``(k, u)``.
    """
    if kind == "congruent":
        r2 = M[0, 0] ** 2 + M[1, 0] ** 2
        dr = (M[0, 0] * dM[:, 1, 0] - M[1, 0] * dM[:, 0, 0]) / r2
        return np.stack([dM[:, 0, 2], dM[:, 1, 2], dr], axis=1)
    if kind == "similarity":
        return np.stack([dM[:, 0, 0], dM[:, 1, 0], dM[:, 0, 2], dM[:, 1, 2]], axis=1)
    if kind == "affine":
        return dM[:, :2, :].reshape(-1, 6)
    h = M.ravel()[:8] / M[2, 2]
    flat = dM.reshape(-1, 9)
    out: FloatArray = (flat[:, :8] - h[None, :] * flat[:, 8:9]) / M[2, 2]
    return out


def _homogeneous(x: FloatArray) -> FloatArray:
    return np.concatenate([x, np.ones((x.shape[0], 1))], axis=1)


def _map(kind: str, M: FloatArray, x: FloatArray, name: str) -> tuple[FloatArray, FloatArray]:
    """Transformed points ``(n, 2)`` and the denominators ``(n,)`` (1 for the affine kinds)."""
    if kind != "projective":
        return x @ M[:2, :2].T + M[:2, 2], np.ones(x.shape[0])
    xh = _homogeneous(x)
    d = xh @ M[2]
    size = np.abs(xh) @ np.abs(M[2])
    bad = np.abs(d) <= 1e-12 * size
    if np.any(bad):
        i = int(np.argwhere(bad)[0][0])
        raise DegenerateConfiguration(
            f"{name}: point {i} lies on the vanishing line of the transform (maps to infinity)"
        )
    return (xh @ M[:2].T) / d[:, None], d


def _model_and_jacobian(kind: str, p: FloatArray, x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Modelled target ``f (n, 2)`` and its Jacobian by the parameters ``(n, 2, u)``.

    One formula for every kind: ``f = M[:2] x~ / (M[2] x~)`` gives
    ``df/dp_k = (dM_k[:2] x~ - f dM_k[2] x~) / (M[2] x~)``.
    """
    M = _matrix(kind, p)
    dM = _dmatrix(kind, p)
    xh = _homogeneous(x)
    d = xh @ M[2]
    f = (xh @ M[:2].T) / d[:, None]
    dnum = np.einsum("kij,nj->nik", dM[:, :2, :], xh)
    dden = xh @ dM[:, 2, :].T
    J: FloatArray = (dnum - f[:, :, None] * dden[:, None, :]) / d[:, None, None]
    return f, J


def _weighted_lstsq(
    A: FloatArray, b: FloatArray, names: tuple[str, ...], what: str
) -> tuple[FloatArray, FloatArray]:
    """Least-squares step ``min |A dx - b|`` and the cofactor matrix ``(A'A)^-1``.

    ``A = sqrt(P) J`` and ``b = sqrt(P) v``. The columns are scaled to unit length (Jacobi
    equilibration) and the system is solved by SVD; a condition number of the scaled matrix
    above ``1 / _DEGENERATE`` is reported as a degenerate configuration (Golub & Van Loan,
    "Matrix Computations", 4th ed., sec. 5.5).
    """
    d = np.sqrt(np.einsum("ij,ij->j", A, A))
    if np.any(d == 0.0):
        k = int(np.argwhere(d == 0.0)[0][0])
        raise DegenerateConfiguration(
            f"{what}: parameter {names[k]} is not determined by the points with positive weight"
        )
    U, s, Vt = np.linalg.svd(A / d, full_matrices=False)
    if s[-1] <= _DEGENERATE * s[0]:
        raise DegenerateConfiguration(
            f"{what}: the points (with their weights) do not determine the parameters "
            f"(condition number {s[0] / s[-1]:.3g} of the scaled design matrix)"
        )
    dx: FloatArray = (Vt.T @ ((U.T @ b) / s)) / d
    Q: FloatArray = ((Vt.T / s**2) @ Vt) / np.outer(d, d)
    return dx, Q


def _wrap(angle: float) -> float:
    return float(np.arctan2(np.sin(angle), np.cos(angle)))


@dataclass(frozen=True, eq=False, init=False)
class Transform2D:
    """A plane transformation of one kind, from its parameters.

    ``Transform2D(kind="affine", params=[a11, a12, tx, a21, a22, ty])``; the parameter order of
    each kind is in the module docstring and in :data:`PARAM_NAMES`. Storing ``kind`` and
    ``list(params)`` and constructing again round-trips exactly.

    Raises
    ------
    ShapeMismatch
        Unknown kind, or ``params`` of the wrong length.
    NonFiniteInput
        NaN or infinity in ``params``.
    DegenerateConfiguration
        A singular transform (zero determinant of its linear part or of the homography).
    """

    kind: TransformKind
    params: FloatArray

    def __init__(self, *, kind: TransformKind, params: ArrayLike) -> None:
        kind = _check_kind(kind)
        p = as_float_array("params", params)
        u = len(PARAM_NAMES[kind])
        if p.shape != (u,):
            raise ShapeMismatch(f"params: the {kind} transform has {u} parameters, got {p.shape}")
        M = _matrix(kind, p)
        A = M[:2, :2]
        if kind == "projective":
            singular = np.linalg.det(M) == 0.0
        else:
            singular = abs(np.linalg.det(A)) <= 1e-12 * float(np.sum(A * A))
        if singular:
            raise DegenerateConfiguration(f"params: the {kind} transform is singular")
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "params", readonly(p))

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of :attr:`params`, e.g. ``('a11', 'a12', 'tx', 'a21', 'a22', 'ty')``."""
        return PARAM_NAMES[self.kind]

    @property
    def matrix(self) -> FloatArray:
        """The 3 x 3 homogeneous matrix (last row ``(0, 0, 1)`` except for the projective)."""
        return readonly(_matrix(self.kind, self.params))

    def apply(self, points: ArrayLike) -> FloatArray:
        """Transform points ``(n, 2)`` (or one point ``(2,)``, returned as ``(1, 2)``).

        Raises
        ------
        DegenerateConfiguration
            projective: a point on the vanishing line (it would map to infinity).
        """
        x = as_points("points", points, 2)
        return _map(self.kind, _matrix(self.kind, self.params), x, "points")[0]

    def jacobian(self, points: ArrayLike) -> FloatArray:
        """Derivatives ``d(x', y') / d(x, y)`` at the points, shape ``(n, 2, 2)``.

        For propagating the precision of measured coordinates through the transform.
        """
        x = as_points("points", points, 2)
        M = _matrix(self.kind, self.params)
        f, d = _map(self.kind, M, x, "points")
        J: FloatArray = (M[None, :2, :2] - f[:, :, None] * M[None, 2:3, :2]) / d[:, None, None]
        return J

    def inverse(self) -> Transform2D:
        """The inverse transform, of the same kind, in closed form.

        congruent: ``r' = -r``, ``t' = -R^T t``; similarity: ``(a', b') = (a, -b) / (a^2 + b^2)``,
        ``t' = -A^-1 t``; affine: ``A' = A^-1``, ``t' = -A^-1 t``; projective: the adjugate of
        ``H`` scaled to ``h33 = 1`` (raises :class:`DegenerateConfiguration` when the target
        origin maps to infinity, which ``h33 = 1`` cannot express).
        """
        p = self.params
        if self.kind == "congruent":
            c, s = np.cos(p[2]), np.sin(p[2])
            t = np.array([-(c * p[0] + s * p[1]), -(-s * p[0] + c * p[1])])
            return Transform2D(kind="congruent", params=np.array([t[0], t[1], -p[2]]))
        if self.kind == "similarity":
            m2 = p[0] ** 2 + p[1] ** 2
            a, b = p[0] / m2, -p[1] / m2
            tx = -(a * p[2] - b * p[3])
            ty = -(b * p[2] + a * p[3])
            return Transform2D(kind="similarity", params=np.array([a, b, tx, ty]))
        M = _matrix(self.kind, p)
        if self.kind == "affine":
            det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
            Ai = np.array([[M[1, 1], -M[0, 1]], [-M[1, 0], M[0, 0]]]) / det
            ti = -Ai @ M[:2, 2]
            return Transform2D(
                kind="affine", params=np.concatenate([[*Ai[0], ti[0]], [*Ai[1], ti[1]]])
            )
        adj = np.array(
            [
                [
                    M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1],
                    M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2],
                    M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1],
                ],
                [
                    M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2],
                    M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0],
                    M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2],
                ],
                [
                    M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0],
                    M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1],
                    M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0],
                ],
            ]
        )
        if adj[2, 2] == 0.0:
            raise DegenerateConfiguration(
                "projective inverse: the target origin maps to infinity, so the inverse cannot "
                "be written with h33 = 1"
            )
        return Transform2D(kind="projective", params=(adj / adj[2, 2]).ravel()[:8])

    # -- derived values --------------------------------------------------------------------

    def _linear_part(self, what: str) -> FloatArray:
        if self.kind == "projective":
            raise ShapeMismatch(f"{what}: not defined for a projective transform")
        return _matrix(self.kind, self.params)[:2, :2]

    @property
    def scale(self) -> float:
        """Scale ``m = sqrt(a^2 + b^2)`` of a similarity (1 for a congruent transform).

        An affine transform has two scales (:attr:`scale_x`, :attr:`scale_y`): asking it for
        one raises :class:`ShapeMismatch`, as does a projective transform.
        """
        if self.kind not in ("congruent", "similarity"):
            raise ShapeMismatch(
                f"scale: a {self.kind} transform has no single scale (see scale_x, scale_y)"
            )
        A = self._linear_part("scale")
        return float(np.hypot(A[0, 0], A[1, 0]))

    @property
    def rotation(self) -> float:
        """Rotation angle (radians, counter-clockwise, in (-pi, pi]) of the x axis."""
        A = self._linear_part("rotation")
        return float(np.arctan2(A[1, 0], A[0, 0]))

    @property
    def scale_x(self) -> float:
        """Length of the image of the x unit vector (affine decomposition, module docstring)."""
        A = self._linear_part("scale_x")
        return float(np.hypot(A[0, 0], A[1, 0]))

    @property
    def scale_y(self) -> float:
        """Length of the image of the y unit vector, negative for a reflection (``det A < 0``)."""
        A = self._linear_part("scale_y")
        sign = 1.0 if np.linalg.det(A) > 0 else -1.0
        return sign * float(np.hypot(A[0, 1], A[1, 1]))

    @property
    def shear(self) -> float:
        """Non-orthogonality (radians, in (-pi, pi]): how much further than 90 deg the image of
        the y axis (``sign(scale_y)`` times it for a reflection) is turned from the image of the
        x axis; 0 for congruent and similarity transforms."""
        A = self._linear_part("shear")
        sign = 1.0 if np.linalg.det(A) > 0 else -1.0
        turn = np.arctan2(-sign * A[0, 1], sign * A[1, 1])
        return _wrap(float(turn - np.arctan2(A[1, 0], A[0, 0])))


@dataclass(frozen=True, kw_only=True, eq=False)
class Transform2DFit:
    """A fitted plane transformation with its residuals and precision.

    Attributes
    ----------
    transform : Transform2D
        The estimate; :meth:`apply`, :meth:`inverse` and the derived values delegate to it.
    residuals : (n, 2)
        ``target - apply(source)``, in target units (also for points of weight 0).
    weights : (n, 2)
        The per-coordinate weights used (inverse variances of the target coordinates).
    dof : int
        Redundancy: target coordinates with a positive weight minus the number of parameters.
    sigma0 : float or None
        ``sqrt(v'Pv / dof)`` (in target units when the weights are 1); ``None`` when
        ``dof == 0``.
    cofactor : (u, u)
        ``(J'PJ)^-1`` of the parameters in the order of :attr:`params`.
    covariance : (u, u)
        ``sigma0**2 * cofactor``; the cofactor itself (a-priori ``sigma0 = 1``) when
        ``dof == 0``.
    iterations : int
        Gauss-Newton iterations (0 for a closed-form solution).
    """

    transform: Transform2D
    residuals: FloatArray
    weights: FloatArray
    dof: int
    sigma0: float | None
    cofactor: FloatArray
    covariance: FloatArray
    iterations: int

    @property
    def kind(self) -> TransformKind:
        """The transform kind."""
        return self.transform.kind

    @property
    def params(self) -> FloatArray:
        """The estimated parameters (order: :data:`PARAM_NAMES`)."""
        return self.transform.params

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of :attr:`params`."""
        return self.transform.param_names

    @property
    def param_std(self) -> FloatArray:
        """Standard deviations of :attr:`params`, ``sqrt(diag(covariance))``."""
        return readonly(np.sqrt(np.diag(self.covariance)))

    @property
    def matrix(self) -> FloatArray:
        """The 3 x 3 homogeneous matrix of the estimate."""
        return self.transform.matrix

    def apply(self, points: ArrayLike) -> FloatArray:
        """Transform points ``(n, 2)`` with the estimate."""
        return self.transform.apply(points)

    def inverse(self) -> Transform2D:
        """The inverse of the estimate (same kind, closed form)."""
        return self.transform.inverse()

    @property
    def scale(self) -> float:
        """See :attr:`Transform2D.scale`."""
        return self.transform.scale

    @property
    def rotation(self) -> float:
        """See :attr:`Transform2D.rotation`."""
        return self.transform.rotation

    @property
    def scale_x(self) -> float:
        """See :attr:`Transform2D.scale_x`."""
        return self.transform.scale_x

    @property
    def scale_y(self) -> float:
        """See :attr:`Transform2D.scale_y`."""
        return self.transform.scale_y

    @property
    def shear(self) -> float:
        """See :attr:`Transform2D.shear`."""
        return self.transform.shear


# -- fitting ----------------------------------------------------------------------------------


def _check_layout(name: str, x: FloatArray, index: NDArray[np.intp], kind: str) -> None:
    """Named checks of a normalised point layout (centroid 0, RMS distance sqrt 2)."""
    n = x.shape[0]
    if n <= 4:
        dist = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
        close = np.triu(dist <= _DEGENERATE, k=1)
        if np.any(close):
            i, j = np.argwhere(close)[0]
            raise DegenerateConfiguration(
                f"{name}: points {int(index[i])} and {int(index[j])} coincide"
            )
    if kind in ("congruent", "similarity"):
        return
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    if sv[1] <= _DEGENERATE * sv[0]:
        raise DegenerateConfiguration(
            f"{name}: the points are collinear; the {kind} transform needs points that are "
            "not all on one line"
        )
    if kind == "projective" and n == 4:
        for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
            a, b = x[j] - x[i], x[k] - x[i]
            cross = abs(a[0] * b[1] - a[1] * b[0])
            if cross <= _DEGENERATE * np.linalg.norm(a) * np.linalg.norm(b):
                raise DegenerateConfiguration(
                    f"{name}: points {int(index[i])}, {int(index[j])}, {int(index[k])} are "
                    "collinear; a projective transform needs 4 points with no 3 on a line"
                )


def _procrustes(xs: FloatArray, xt: FloatArray, W: FloatArray) -> FloatArray:
    """Weighted plane Procrustes (rotation and shift): the congruent LS fit for ``wx == wy``."""
    w = W.min(axis=1)
    if np.count_nonzero(w) < 2:
        w = W.mean(axis=1)
    ms = w @ xs / w.sum()
    mt = w @ xt / w.sum()
    a, b = xs - ms, xt - mt
    num = float(w @ (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    den = float(w @ (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    if np.hypot(num, den) <= _DEGENERATE * float(
        w @ (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    ):
        raise DegenerateConfiguration("congruent: the rotation is not determined by the points")
    r = np.arctan2(num, den)
    c, s = np.cos(r), np.sin(r)
    t = mt - np.array([c * ms[0] - s * ms[1], s * ms[0] + c * ms[1]])
    return np.array([t[0], t[1], r])


def _dlt(xs: FloatArray, xt: FloatArray, W: FloatArray) -> FloatArray:
    """Normalised DLT start of the homography (Hartley & Zisserman, alg. 4.2), ``h33 = 1``."""
    n = xs.shape[0]
    x, y = xs[:, 0], xs[:, 1]
    X, Y = xt[:, 0], xt[:, 1]
    one, zero = np.ones(n), np.zeros(n)
    r1 = np.stack([x, y, one, zero, zero, zero, -X * x, -X * y, -X], axis=1)
    r2 = np.stack([zero, zero, zero, x, y, one, -Y * x, -Y * y, -Y], axis=1)
    A = np.concatenate([r1 * np.sqrt(W[:, :1]), r2 * np.sqrt(W[:, 1:])])
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    if s[7] <= _DEGENERATE * s[0]:
        raise DegenerateConfiguration(
            "projective: the points (with their weights) do not determine a homography"
        )
    h = Vt[-1]
    if abs(h[8]) <= _DEGENERATE:
        raise DegenerateConfiguration(
            "projective: the centroid of the source points maps to infinity"
        )
    return np.array(h[:8] / h[8])


def _normaliser(x: FloatArray, W: FloatArray) -> tuple[FloatArray, float]:
    """Weighted centroid per coordinate and the RMS distance of the weighted coordinates."""
    sw = W.sum(axis=0)
    c = (W * x).sum(axis=0) / sw
    rms = float(np.sqrt(x.shape[1] * np.sum(W * (x - c) ** 2) / sw.sum()))
    return c, rms


def fit_transform2d(
    kind: TransformKind,
    *,
    source: ArrayLike,
    target: ArrayLike,
    weights: ArrayLike | None = None,
    max_iterations: int = 50,
) -> Transform2DFit:
    """Fit a plane transformation ``target ~ M(source)`` by weighted least squares.

    Parameters
    ----------
    kind : {'congruent', 'similarity', 'affine', 'projective'}
        See the module docstring for the parameters of each kind.
    source, target : (n, 2)
        Corresponding points, e.g. measured pixel positions of the fiducial marks and their
        calibrated image coordinates (mm).
    weights : (n,) or (n, 2), optional
        Inverse variances of the target coordinates, per point or per coordinate (default 1).
        A weight of 0 removes that coordinate from the fit (its value must still be finite).
    max_iterations : int
        Limit of the Gauss-Newton iterations (congruent with anisotropic weights, projective).

    Returns
    -------
    Transform2DFit

    Raises
    ------
    ShapeMismatch
        Unknown ``kind``; arrays of the wrong shape or of different lengths; negative weights.
    NonFiniteInput
        NaN or infinity in an input.
    TooFewPoints
        Fewer points (with a positive weight) than the kind's minimum, or fewer weighted
        coordinates than parameters.
    DegenerateConfiguration
        Coincident points, collinear points (affine, projective), three collinear points of four
        (projective), a singular fitted transform (target collinear or coincident), or weights
        that leave a parameter undetermined; the message names the argument and points.
    NoConvergence
        Gauss-Newton did not converge within ``max_iterations``.

    Notes
    -----
    Sources of the method: module docstring.
    """
    k = _check_kind(kind)
    if max_iterations < 1:
        raise ShapeMismatch(f"max_iterations: must be >= 1, got {max_iterations}")
    names = PARAM_NAMES[k]
    u = len(names)
    xs = as_points("source", source, 2)
    xt = as_points("target", target, 2)
    n = same_length(source=xs, target=xt)
    W = weights_for("weights", weights, n, 2)
    used = W.max(axis=1) > 0
    n_used = int(np.count_nonzero(used))
    minimum = MIN_POINTS[k]
    if n_used < minimum:
        raise TooFewPoints(
            f"source/target: {n_used} point(s) with a positive weight ({n} given); "
            f"a {k} transform needs at least {minimum}"
        )
    n_obs = int(np.count_nonzero(W > 0))
    if n_obs < u:
        raise TooFewPoints(
            f"weights: {n_obs} target coordinates with a positive weight; "
            f"a {k} transform has {u} parameters"
        )
    for j, axis in enumerate("xy"):
        if not np.any(W[:, j] > 0):
            raise DegenerateConfiguration(
                f"weights: no target {axis} coordinate has a positive weight"
            )
    index = np.flatnonzero(used)

    # Hartley normalisation: centroid 0, RMS distance sqrt(2).
    cs, rms_s = _normaliser(xs[used], np.ones((n_used, 2)))
    if rms_s <= 1e-12 * float(np.abs(xs[used]).max()):
        raise DegenerateConfiguration("source: all points (with a positive weight) coincide")
    ct, rms_t = _normaliser(xt, W)
    if rms_t <= 1e-12 * float(np.abs(xt[W > 0]).max()):
        raise DegenerateConfiguration("target: all points (with a positive weight) coincide")
    ks = np.sqrt(2.0) / rms_s
    kt = ks if k == "congruent" else np.sqrt(2.0) / rms_t
    xs_n = (xs - cs) * ks
    xt_n = (xt - ct) * kt
    _check_layout("source", xs_n[used], index, k)
    if k in ("affine", "projective") and np.all(W[used] > 0):
        _, rms_tu = _normaliser(xt[used], np.ones((n_used, 2)))
        _check_layout("target", (xt[used] - ct) * (np.sqrt(2.0) / rms_tu), index, k)

    sw = np.sqrt(W)
    what = f"{k} fit"

    def design(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        f, J = _model_and_jacobian(k, p, xs_n)
        A = (sw[:, :, None] * J).reshape(2 * n, u)
        b = (sw * (xt_n - f)).ravel()
        return A, b, J

    iterations = 0
    if k in ("similarity", "affine"):
        A, b, _ = design(np.zeros(u))
        p, _ = _weighted_lstsq(A, b, names, what)
    else:
        if k == "congruent":
            p = _procrustes(xs_n, xt_n, W)
            iterative = not np.array_equal(W[:, 0], W[:, 1])
        else:
            p = _dlt(xs_n, xt_n, W)
            iterative = True
        if iterative:
            converged = False
            for iterations in range(1, max_iterations + 1):  # noqa: B007
                A, b, J = design(p)
                cost = float(b @ b)
                dp, _ = _weighted_lstsq(A, b, names, what)
                if float(np.abs(J @ dp).max()) <= _STEP_TOL:  # converged to rounding level
                    p = p + dp
                    converged = True
                    break
                step = 1.0
                for _ in range(40):
                    b_new = design(p + step * dp)[1]
                    if float(b_new @ b_new) <= cost * (1.0 + 1e-10):
                        break
                    step *= 0.5
                else:
                    raise NoConvergence(f"{what}: Gauss-Newton found no step that lowers the cost")
                p = p + step * dp
            if not converged:
                raise NoConvergence(
                    f"{what}: no convergence in {max_iterations} Gauss-Newton iterations"
                )

    # Precision at the solution (normalised parameters), then the exact map back.
    A, b, _ = design(p)
    _, Qn = _weighted_lstsq(A, b, names, what)
    Mn = _matrix(k, p)
    if k == "projective":  # Hadamard's bound: |det| <= product of the row norms
        singular = abs(np.linalg.det(Mn)) <= 1e-12 * float(np.prod(np.linalg.norm(Mn, axis=1)))
    else:
        singular = abs(np.linalg.det(Mn[:2, :2])) <= 1e-12 * float(np.sum(Mn[:2, :2] ** 2))
    if singular:
        raise DegenerateConfiguration(
            f"target: the fitted {k} transform is singular (the target points are collinear "
            "or coincide)"
        )
    Ts = np.array([[ks, 0.0, -ks * cs[0]], [0.0, ks, -ks * cs[1]], [0.0, 0.0, 1.0]])
    Tt_inv = np.array([[1.0 / kt, 0.0, ct[0]], [0.0, 1.0 / kt, ct[1]], [0.0, 0.0, 1.0]])
    M = Tt_inv @ Mn @ Ts
    params = _params_from_matrix(k, M)
    G = _params_differential(k, M, Tt_inv @ _dmatrix(k, p) @ Ts).T  # (u, u): dp / dp_n
    # Residuals in target units are v_n / kt, so (J'PJ)^-1 = kt^2 (J_n' P J_n)^-1.
    cofactor = G @ (kt**2 * Qn) @ G.T
    cofactor = 0.5 * (cofactor + cofactor.T)
    transform = Transform2D(kind=k, params=params)
    residuals = xt - transform.apply(xs)
    dof = n_obs - u
    vpv = float(np.sum(W * residuals**2))
    sigma0 = float(np.sqrt(vpv / dof)) if dof > 0 else None
    covariance = cofactor * (sigma0**2 if sigma0 is not None else 1.0)
    return Transform2DFit(
        transform=transform,
        residuals=readonly(residuals),
        weights=readonly(W),
        dof=dof,
        sigma0=sigma0,
        cofactor=readonly(cofactor),
        covariance=readonly(covariance),
        iterations=iterations,
    )
