"""Relative orientation (relativní orientace) of a stereo pair: >= 5 tie points, no start values.

The model frame is the image space of the left image (CONVENTIONS.md, Coordinate systems and
Rotation): the left projection centre at the origin, the left rotation the identity, and the
right image at ``position`` (the base, ``|position| = 1``) with the image-to-model rotation
``rotation``. Image vectors are ``p = (x - x0, y - y0, -f)`` (mm); a point lies on the ray
``X = mu p_L`` of the left image and on ``X = b + lambda R p_R`` of the right one, with
``mu, lambda > 0`` in front of both images.

The coplanarity condition of each tie point (Kraus, "Photogrammetry", vol. 1, sec. 4.3; the
seed's "Relativní a absolutní orientace": a model from the vertical parallaxes of at least five
points)::

    g = b . (p_L x R p_R) = 0,   i.e.  p_L^T E p_R = 0  with  E = [b]x R  (up to sign)

(the essential matrix of Hartley & Zisserman, "Multiple View Geometry", 2nd ed., sec. 9.6,
with their first camera our right image and their second our left image).

Solution steps (no initial values are needed):

1. Start values.

   * ``n >= 8``: the normalised linear eight-point estimate of ``E`` (Hartley, "In defence of the
     eight-point algorithm", IEEE PAMI 19(6), 1997; H&Z sec. 11.2) on homogeneous image
     vectors ``u = p / (-f)``, each image's set moved to its centroid and scaled to a mean
     distance of sqrt(2); ``E`` is projected onto the essential matrices (singular values
     1, 1, 0) and decomposed into its four ``(R, b)`` candidates (H&Z sec. 9.6.2, result 9.19);
     the one with the most points in front of both images is taken. When the linear system does
     not have a clear one-dimensional null space (object points in one plane, which is a
     critical configuration for the eight-point method, H&Z sec. 11.9; or too little relief
     for the noise) the five-point solver below is used instead.
   * ``5 <= n < 8`` (and the fallback above): the five-point solver of Stewenius, Engels &
     Nister, "Recent developments on direct relative orientation", ISPRS J. 60, 2006 (the
     Groebner-basis form of Nister, IEEE PAMI 26(6), 2004): the four-dimensional null space of
     the five linear equations, the ten cubic constraints ``det E = 0`` and
     ``2 E E^T E - tr(E E^T) E = 0`` in 20 monomials, Gauss-Jordan elimination and the
     eigenvectors of the 10 x 10 action matrix of ``x``; each real root is decomposed as above.
     It runs on every 5-subset when there are at most 21 of them, otherwise on 21 subsets drawn
     with a fixed seed (so the result is reproducible). The candidates are ranked by the number
     of points in front of both images, then by their Sampson cost on all points.

2. Least squares refinement of the best candidates by a Gauss-Helmert adjustment of the
   coplanarity conditions (Niemeier, "Ausgleichungsrechnung", sec. 4.6; Mikhail & Ackermann,
   "Observations and Least Squares", ch. 10), iterated at the adjusted observations, so that the
   result minimises ``sum p v^2`` of the image coordinate corrections ``v`` subject to exact
   coplanarity (the two-view "gold standard" of H&Z sec. 11.3; each condition is weighted by the
   inverse of its propagated variance ``B Q_ll B^T``, the Sampson weighting, so that ``sigma0``
   is in the units of the image coordinates). Five unknowns: a rotation increment ``delta``
   of the right image (``R <- R exp([delta]x)``) and two increments of the base direction in
   its tangent plane (``b <- (b + t1 e1 + t2 e2) / |...|``).

3. The model points by forward intersection (:func:`.intersection.intersect`), which raises if a
   point lies behind an image. Its reprojection residuals equal ``residuals`` (the optimal
   correction of the image coordinates and the optimal intersection are the same problem).

No base: when the rays of the two images are related by a pure rotation (zero base, a camera
that only turned) the base direction is not determined. Noise-free, this shows as no parallax
at all after the best rotation (Wahba's problem); with noise, as an F-test of the rotation-only
fit against the relative orientation (:func:`_check_parallax`), which needs ``n >= 6``.

Which solution is returned: every refined candidate with all points in front of both images is
kept; the one with the smallest ``sum p v^2`` wins. Candidates that fit equally well (``sum p v^2``
within rounding of the best: always so with exactly five points, where up to ten solutions fit
exactly, and possibly with noise-free points all in one plane, which admit two, Longuet-Higgins,
Proc. R. Soc. Lond. B 227, 1986) are broken by the smallest rotation angle between the two
images (the pair nearest to parallel viewing directions, as in aerial photogrammetry; with five
points of a convergent pair this is not always the true one); the others are reported in
``alternatives``. Very weak geometry (a base direction with a standard deviation of degrees)
converges slowly and may end in :class:`NoConvergence`; ``max_iterations`` can be raised.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import f as f_distribution

from ._validate import (
    FloatArray,
    as_float_array,
    as_points,
    positive_scalar,
    readonly,
    same_length,
    weights_for,
)
from .errors import (
    DegenerateConfiguration,
    NoConvergence,
    PhotogrammetryError,
    ShapeMismatch,
    TooFewPoints,
)
from .intersection import intersect
from .rotation import angles_from_matrix, rotation_derivatives, skew

__all__ = ["RelativeOrientationResult", "relative_orientation"]

Method = Literal["eight-point", "five-point"]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: Largest number of 5-point subsets the five-point solver runs on.
MAX_SUBSETS = 21
#: Candidates refined by least squares (all admissible ones with exactly five points).
MAX_REFINED = 4
#: The eight-point null space counts as one-dimensional when sigma_8 >= this * sigma_9 and
#: sigma_8 >= EIGHT_POINT_REL * sigma_1 (singular values of the normalised design matrix).
EIGHT_POINT_GAP = 10.0
EIGHT_POINT_REL = 1e-8
#: Significance level of the test "the base is zero" (a pure rotation fits as well), and the
#: cap on its critical value: F(8, 1) of six points has so heavy a tail (0.999 quantile 6e5)
#: that real pairs would fail; with the cap a noisy pure rotation of six points passes with
#: probability 2.4 % (0.1 % with seven points, 5e-5 with eight).
PARALLAX_ALPHA = 1e-3
PARALLAX_F_CAP = 1000.0


@dataclass(frozen=True)
class RelativeOrientationResult:
    """A relatively oriented stereo pair in the model frame (the left image space).

    Attributes
    ----------
    rotation : (3, 3)
        Image-to-model rotation ``R`` of the right image (CONVENTIONS.md, Rotation); the left
        image's rotation is the identity.
    position : (3,)
        Projection centre of the right image, the base ``b`` (unit length); the left one is at
        the origin.
    angles : (3,)
        omega, phi, kappa of ``rotation`` in radians (:func:`.rotation.angles_from_matrix`).
    model_points : (n, 3)
        The tie points intersected in the model (model units: base length 1).
    residuals : (n, 4)
        Observed minus adjusted image coordinates ``(xL, yL, xR, yR)`` (mm) of the
        Gauss-Helmert adjustment: the smallest weighted corrections that make every pair of
        rays coplanar (equal, to rounding, to the reprojection residuals of the intersection).
    sigma0 : float
        ``sqrt(sum p v^2 / dof)``; in mm with the default unit weights, unitless against
        ``weights``. NaN when ``dof == 0`` (exactly five points).
    dof : int
        Redundancy ``n - 5``.
    cofactor : (5, 5)
        ``(A^T (B Q B^T)^-1 A)^-1`` of the parameters below, with the weights taken as exact
        inverse variances.
    covariance : (5, 5)
        ``sigma0**2 * cofactor``, or ``cofactor`` when ``dof == 0``. Parameters in order:
        omega, phi, kappa (rad) of the right image, then ``t1, t2``, the base direction's
        components along ``base_tangents[0]`` and ``base_tangents[1]`` (unitless, i.e. radians
        of the base direction), both perpendicular to ``position``. The angles' block is
        propagated from the adjustment's local rotation increment ``delta`` (``R exp([delta]x)``)
        by ``d(omega, phi, kappa) = G^-1 delta`` with ``[G_a]x = R^T dR/da``.
    base_tangents : (2, 3)
        Orthonormal ``e1, e2`` perpendicular to the base: ``e1 = k x b / |k x b|`` with ``k`` the
        model z axis (the y axis when ``|b_z| > 0.9``), ``e2 = b x e1``. For a base along x these
        are the y and z axes (the classical ``by``, ``bz``).
    iterations : int
        Gauss-Helmert iterations of the returned solution.
    method : {"eight-point", "five-point"}
        Which solver gave the start values.
    alternatives : tuple of (rotation, position)
        The other distinct solutions, each with every point in front of both images, that fit
        as well as the returned one (see the module notes): empty when the solution is unique.
        With exactly five points there are usually some; nothing in the data tells them apart.
    """

    rotation: FloatArray
    position: FloatArray
    angles: FloatArray
    model_points: FloatArray
    residuals: FloatArray
    sigma0: float
    dof: int
    cofactor: FloatArray
    covariance: FloatArray
    base_tangents: FloatArray
    iterations: int
    method: Method
    alternatives: tuple[tuple[FloatArray, FloatArray], ...]


@dataclass(frozen=True)
class _Refined:
    rotation: FloatArray
    base: FloatArray
    corrections: FloatArray  # v = adjusted - observed, (n, 4)
    vpv: float
    normal: FloatArray  # (5, 5) in (delta, t)
    tangents: FloatArray
    iterations: int


# ----------------------------------------------------------------------------- small helpers


def _per_image(name: str, value: ArrayLike, dim: int) -> FloatArray:
    """A value given once for both images or once per image: returns shape ``(2,)``/``(2, dim)``."""
    arr = as_float_array(name, value)
    single = () if dim == 0 else (dim,)
    if arr.shape == single:
        return np.stack([arr, arr])
    if arr.shape == (2, *single):
        return arr
    raise ShapeMismatch(
        f"{name}: expected shape {single} (both images) or {(2, *single)} (left, right), "
        f"got {arr.shape}"
    )


def _tangents(b: FloatArray) -> FloatArray:
    """Orthonormal basis ``(e1, e2)`` of the plane perpendicular to the unit vector ``b``."""
    k = np.array([0.0, 0.0, 1.0]) if abs(b[2]) <= 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(k, b)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(b, e1)])


def _exp_rotation(w: FloatArray) -> FloatArray:
    """Rodrigues' formula ``exp([w]x)``."""
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-12:
        out: FloatArray = np.eye(3) + K + 0.5 * K @ K
        return out
    return np.asarray(
        np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K,
        dtype=np.float64,
    )


def _rotation_angle(R: FloatArray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _vectors(obs: FloatArray, focal: FloatArray, pp: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Image vectors ``p = (x - x0, y - y0, -f)`` of the left and right image, each (n, 3)."""
    n = obs.shape[0]
    pL = np.empty((n, 3))
    pR = np.empty((n, 3))
    pL[:, :2] = obs[:, 0:2] - pp[0]
    pR[:, :2] = obs[:, 2:4] - pp[1]
    pL[:, 2] = -focal[0]
    pR[:, 2] = -focal[1]
    return pL, pR


def _depths(
    pL: FloatArray, pR: FloatArray, R: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Ray parameters ``mu, lambda`` of the points nearest to both rays (batched over R, b).

    ``mu p_L ~ b + lambda R p_R`` in least squares; shapes broadcast: ``R (..., 3, 3)``,
    ``b (..., 3)`` give ``(..., n)``.
    """
    v = np.einsum("...ij,nj->...ni", R, pR)
    aa = np.einsum("ni,ni->n", pL, pL)
    bb = np.einsum("...ni,...ni->...n", v, v)
    ab = np.einsum("ni,...ni->...n", pL, v)
    rb1 = np.einsum("ni,...i->...n", pL, b)
    rb2 = np.einsum("...ni,...i->...n", v, b)
    det = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = (bb * rb1 - ab * rb2) / det
        lam = (ab * rb1 - aa * rb2) / det
    return mu, lam


def _in_front(pL: FloatArray, pR: FloatArray, R: FloatArray, b: FloatArray) -> BoolArray:
    """Whether each point lies in front of both images (``mu > 0`` and ``lambda > 0``)."""
    mu, lam = _depths(pL, pR, R, b)
    return np.asarray((mu > 0) & (lam > 0), dtype=np.bool_)


def _decompose(E: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The four ``(R, b)`` of essential matrices ``E (..., 3, 3)``, ``(..., 4, 3, 3), (..., 4, 3)``.

    H&Z sec. 9.6.2: ``E = U diag(1, 1, 0) V^T`` with ``det U, det V > 0``;
    ``R = U W V^T`` or ``U W^T V^T``, ``b = +-u3``.
    """
    U, _, Vt = np.linalg.svd(E)
    U = U * np.where(np.linalg.det(U) < 0, -1.0, 1.0)[..., None, None]
    Vt = Vt * np.where(np.linalg.det(Vt) < 0, -1.0, 1.0)[..., None, None]
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R1 = U @ W @ Vt
    R2 = U @ W.T @ Vt
    u3 = U[..., :, 2]
    Rs = np.stack([R1, R1, R2, R2], axis=-3)
    bs = np.stack([u3, -u3, u3, -u3], axis=-2)
    return Rs, bs


def _best_decomposition(
    E: FloatArray, pL: FloatArray, pR: FloatArray
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Per essential matrix ``(k, 3, 3)`` the candidate with most points in front of both images."""
    Rs, bs = _decompose(E)  # (k, 4, 3, 3), (k, 4, 3)
    count = _in_front(pL, pR, Rs, bs).sum(axis=-1)  # (k, 4)
    pick = np.argmax(count, axis=1)
    k = np.arange(E.shape[0])
    return Rs[k, pick], bs[k, pick], count[k, pick]


# ----------------------------------------------------------------------------- start values


def _hartley(u: FloatArray) -> FloatArray:
    """Hartley's (1997) normalising similarity of 2D points: centroid 0, mean distance sqrt(2)."""
    c = u.mean(axis=0)
    d = float(np.mean(np.linalg.norm(u - c, axis=1)))
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _eight_point(uL: FloatArray, uR: FloatArray) -> FloatArray | None:
    """Normalised eight-point essential matrix, or None if its null space is not 1-dimensional."""
    TL = _hartley(uL[:, :2])
    TR = _hartley(uR[:, :2])
    a = uL @ TL.T
    c = uR @ TR.T
    A = (a[:, :, None] * c[:, None, :]).reshape(-1, 9)
    if A.shape[0] < 9:
        A = np.vstack([A, np.zeros((9 - A.shape[0], 9))])
    _, s, Vt = np.linalg.svd(A, full_matrices=False)  # A has >= 9 rows: Vt is 9 x 9
    if s[7] < EIGHT_POINT_GAP * s[8] or s[7] < EIGHT_POINT_REL * s[0]:
        return None
    E = TL.T @ Vt[8].reshape(3, 3) @ TR
    U, _, Vt2 = np.linalg.svd(E)
    out: FloatArray = U @ np.diag([1.0, 1.0, 0.0]) @ Vt2
    return out


def _monomials() -> tuple[list[tuple[int, int, int]], FloatArray]:
    """The 20 monomials of degree <= 3 in (x, y, z), graded reverse lexicographic, and the
    multiplication table ``T[a, b, c] = 1`` where ``m_a m_b = m_c``."""
    cubic = [(3, 0, 0), (2, 1, 0), (1, 2, 0), (0, 3, 0), (2, 0, 1)]
    cubic += [(1, 1, 1), (0, 2, 1), (1, 0, 2), (0, 1, 2), (0, 0, 3)]
    rest = [(2, 0, 0), (1, 1, 0), (0, 2, 0), (1, 0, 1), (0, 1, 1), (0, 0, 2)]
    rest += [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)]
    mono = cubic + rest
    index = {m: i for i, m in enumerate(mono)}
    T = np.zeros((20, 20, 20))
    for (i, ma), (j, mb) in itertools.product(enumerate(mono), enumerate(mono)):
        mc = (ma[0] + mb[0], ma[1] + mb[1], ma[2] + mb[2])
        if mc in index:
            T[i, j, index[mc]] = 1.0
    return mono, T


_MONO, _MUL = _monomials()
_IDX = {m: i for i, m in enumerate(_MONO)}
_LEVI = np.zeros((3, 3, 3))
for _i, _j, _k in itertools.permutations(range(3)):
    _LEVI[_i, _j, _k] = np.linalg.det(np.eye(3)[[_i, _j, _k]])


def _action_rows() -> list[tuple[bool, int]]:
    """For each quotient basis monomial b_i (the last 10): x * b_i is (is_basis, index)."""
    rows = []
    for m in _MONO[10:]:
        xm = (m[0] + 1, m[1], m[2])
        j = _IDX[xm]
        rows.append((j >= 10, j - 10 if j >= 10 else j))
    return rows


_ACTION = _action_rows()


def _five_point(uL: FloatArray, uR: FloatArray) -> FloatArray:
    """Essential matrices of five-point subsets, ``uL, uR (k, 5, 3)`` -> ``(m, 3, 3)`` (real roots).

    Stewenius, Engels & Nister (2006), sec. 3: ``E = x X + y Y + z Z + W`` on the null space of
    the 5 x 9 system, ten cubic constraints, elimination onto the quotient basis
    ``x^2, xy, y^2, xz, yz, z^2, x, y, z, 1`` and the eigenvectors of the action matrix of x.
    """
    k = uL.shape[0]
    Q = (uL[:, :, :, None] * uR[:, :, None, :]).reshape(k, 5, 9)
    _, _, Vt = np.linalg.svd(Q)  # (k, 9, 9)
    basis = Vt[:, 5:9].reshape(k, 4, 3, 3)  # X, Y, Z, W
    Ep = np.zeros((k, 3, 3, 20))
    for var, mono in enumerate([(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)]):
        Ep[..., _IDX[mono]] = basis[:, var]
    T = _MUL
    EEt = np.einsum("kija,kljb,abc->kilc", Ep, Ep, T, optimize=True)
    EEtE = np.einsum("kilc,klmb,cbd->kimd", EEt, Ep, T, optimize=True)
    tr = np.einsum("kiic->kc", EEt)
    trE = np.einsum("kc,kimb,cbd->kimd", tr, Ep, T, optimize=True)
    cof = np.einsum("abc,kbp,kcq,pqr->kar", _LEVI, Ep[:, 1], Ep[:, 2], T, optimize=True)
    det = np.einsum("kap,kar,prs->ks", Ep[:, 0], cof, T, optimize=True)
    A = np.concatenate([det[:, None, :], (2.0 * EEtE - trE).reshape(k, 9, 20)], axis=1)
    out: list[FloatArray] = []
    for i in range(k):  # loop over subsets (at most MAX_SUBSETS), not over points
        try:
            G = np.linalg.solve(A[i, :, :10], A[i, :, 10:])
        except np.linalg.LinAlgError:
            continue
        if not np.all(np.isfinite(G)):
            continue
        M = np.zeros((10, 10))
        for r, (is_basis, j) in enumerate(_ACTION):
            if is_basis:
                M[r, j] = 1.0
            else:
                M[r] = -G[j]
        w, V = np.linalg.eig(M)
        for col in range(10):
            vec = V[:, col]
            if abs(w[col].imag) > 1e-8 * max(1.0, abs(w[col].real)) or abs(vec[9]) < 1e-12:
                continue
            xyz = (vec[6:9] / vec[9]).real
            E = np.einsum("v,vij->ij", np.append(xyz, 1.0), basis[i])
            nE = np.linalg.norm(E)
            if nE > 0 and np.isfinite(nE):
                out.append(E / nE)
    return np.array(out).reshape(-1, 3, 3)


def _subsets(n: int) -> IntArray:
    """Index sets of 5 points for the five-point solver (all, or MAX_SUBSETS drawn, seeded)."""
    if math.comb(n, 5) <= MAX_SUBSETS:
        return np.array(list(itertools.combinations(range(n), 5)), dtype=np.int64)
    rng = np.random.default_rng(20060101)
    return np.array(
        [rng.choice(n, size=5, replace=False) for _ in range(MAX_SUBSETS)], dtype=np.int64
    )


# ----------------------------------------------------------------------------- adjustment


def _linearise(
    pL: FloatArray, pR: FloatArray, R: FloatArray, b: FloatArray, tangents: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Misclosures ``g (n,)``, ``B = dg/d(xL, yL, xR, yR) (n, 4)``, ``A = dg/d(delta, t) (n, 5)``.

    ``g = b . (p_L x R p_R)``; ``dg/dp_L = R p_R x b``, ``dg/dp_R = R^T (b x p_L)``;
    ``R -> R exp([delta]x)`` gives ``dg/ddelta = p_R x R^T (b x p_L)``; ``b -> b + t_k e_k``
    gives ``dg/dt_k = e_k . (p_L x R p_R)``.
    """
    v = pR @ R.T
    cross_lv = np.cross(pL, v)
    g = cross_lv @ b
    c = np.cross(b, pL) @ R  # rows R^T (b x p_L)
    B = np.concatenate([np.cross(v, b)[:, :2], c[:, :2]], axis=1)
    A = np.concatenate([np.cross(pR, c), cross_lv @ tangents.T], axis=1)
    return g, B, A


def _sampson_cost(
    pL: FloatArray, pR: FloatArray, R: FloatArray, b: FloatArray, Q: FloatArray
) -> FloatArray:
    """Sampson cost ``sum g^2 / (B Q B^T)`` of candidates ``R (k, 3, 3)``, ``b (k, 3)`` -> (k,)."""
    v = np.einsum("kij,nj->kni", R, pR)
    g = np.einsum("kni,ki->kn", np.cross(pL[None], v), b)
    dL = np.cross(v, b[:, None, :])[..., :2]
    dR = np.einsum("kni,kij->knj", np.cross(b[:, None, :], pL[None]), R)[..., :2]
    var = np.einsum("knj,nj->kn", dL**2, Q[:, :2]) + np.einsum("knj,nj->kn", dR**2, Q[:, 2:])
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = np.where(var > 0, g**2 / var, np.inf).sum(axis=1)
    return np.asarray(np.where(np.isfinite(cost), cost, np.inf))


def _refine(
    obs: FloatArray,
    Q: FloatArray,
    focal: FloatArray,
    pp: FloatArray,
    R0: FloatArray,
    b0: FloatArray,
    max_iterations: int,
    tolerance: float,
) -> _Refined:
    """Gauss-Helmert adjustment of the coplanarity conditions from ``(R0, b0)``.

    Linearised at the adjusted observations ``l + v`` (Niemeier sec. 4.6):
    ``A dx + B v + w = 0`` with ``w = g(l + v) - B v``; ``M = B Q B^T`` per condition;
    ``(A^T M^-1 A) dx = -A^T M^-1 w``; ``v = -Q B^T M^-1 (A dx + w)``.
    """
    R = R0.copy()
    b = b0 / np.linalg.norm(b0)
    v = np.zeros_like(obs)
    for it in range(1, max_iterations + 1):
        tangents = _tangents(b)
        pL, pR = _vectors(obs + v, focal, pp)
        g, B, A = _linearise(pL, pR, R, b, tangents)
        w = g - np.einsum("nj,nj->n", B, v)
        M = np.einsum("nj,nj->n", B * B, Q)
        if np.any(M <= 0):
            bad = int(np.argwhere(M <= 0)[0][0])
            raise DegenerateConfiguration(
                f"point {bad}: its coplanarity condition does not depend on its image "
                "coordinates (a ray along the base)"
            )
        Ai = A / M[:, None]
        N = A.T @ Ai
        rhs = -(Ai.T @ w)
        if not np.all(np.isfinite(N)) or np.linalg.cond(N) > 1e14:
            raise DegenerateConfiguration(
                "relative orientation: the normal matrix is singular; the points do not "
                "determine the five elements (points in a plane through a projection centre, "
                "on a line, or no parallax)"
            )
        dx = np.linalg.solve(N, rhs)
        k = (A @ dx + w) / M
        v = -Q * B * k[:, None]
        R = R @ _exp_rotation(dx[:3])
        b = b + tangents.T @ dx[3:]
        b /= np.linalg.norm(b)
        # Converged when every increment is below ``tolerance`` or below 1e-6 of its own
        # standard deviation (noisy data end on rounding long before 1e-12).
        dof = obs.shape[0] - 5
        var = float(np.sum(k * k * M)) / dof if dof > 0 else 0.0
        sd = np.sqrt(np.abs(np.diag(np.linalg.inv(N))) * var)
        if np.all(np.abs(dx) < np.maximum(tolerance, 1e-6 * sd)):
            tangents = _tangents(b)
            pL, pR = _vectors(obs + v, focal, pp)
            _, B, A = _linearise(pL, pR, R, b, tangents)
            M = np.einsum("nj,nj->n", B * B, Q)
            N = A.T @ (A / M[:, None])
            vpv = float(np.sum(v * v / Q))
            return _Refined(R, b, v, vpv, N, tangents, it)
    raise NoConvergence(
        f"relative orientation: no convergence in {max_iterations} iterations "
        f"(last step {np.abs(dx).max():.3g})"
    )


# ----------------------------------------------------------------------------- public API


def relative_orientation(
    *,
    left_mm: ArrayLike,
    right_mm: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
    weights: ArrayLike | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-12,
) -> RelativeOrientationResult:
    """Relative orientation of a stereo pair from tie points, without initial values.

    Parameters
    ----------
    left_mm, right_mm : (n, 2)
        Image coordinates x', y' (mm, distortion removed) of the same ``n >= 5`` tie points in
        the left and the right image.
    focal_mm : scalar or (2,)
        Camera constant f (mm): one value for both images, or ``(f_left, f_right)``.
    principal_point_mm : (2,) or (2, 2)
        Principal point ``(x0, y0)`` (mm): one for both images, or rows ``[left, right]``.
    weights : (n,) or (n, 4), optional
        Inverse variances (1/mm^2) of the image coordinates, per point or per coordinate in the
        order ``(xL, yL, xR, yR)``; must be > 0. Default 1 (sigma0 then in mm).
    max_iterations, tolerance
        The Gauss-Helmert iteration stops when no increment exceeds ``tolerance`` (rad, or
        unitless for the base direction).

    Returns
    -------
    RelativeOrientationResult

    Raises
    ------
    TooFewPoints
        Fewer than five points.
    ShapeMismatch
        Wrong shapes, the two point lists of different length, ``focal_mm <= 0``, a weight
        <= 0.
    NonFiniteInput
        NaN or infinity in any input.
    DegenerateConfiguration
        Fewer than five distinct points; no parallax (all rays of both images related by a pure
        rotation: zero base or a pure rotation of the camera); a configuration whose normal
        matrix is singular; no solution with every point in front of both images.
    NoConvergence
        The least squares iteration did not converge.

    Notes
    -----
    See the module docstring for the method and its sources, and for which of several
    equally fitting solutions is returned.
    """
    left = as_points("left_mm", left_mm, 2)
    right = as_points("right_mm", right_mm, 2)
    n = same_length(left_mm=left, right_mm=right)
    if n < 5:
        raise TooFewPoints(f"left_mm/right_mm: {n} points given, at least 5 needed")
    focal = _per_image("focal_mm", focal_mm, 0)
    if np.any(focal <= 0):
        raise ShapeMismatch(f"focal_mm: must be > 0, got {focal.tolist()}")
    pp = _per_image("principal_point_mm", principal_point_mm, 2)
    W = weights_for("weights", weights, n, 4)
    if np.any(W <= 0):
        i = int(np.argwhere(W <= 0)[0][0])
        raise ShapeMismatch(f"weights: weight <= 0 at point {i}; drop the point instead")
    if int(max_iterations) < 1:
        raise ShapeMismatch(f"max_iterations: must be >= 1, got {max_iterations}")
    tol = positive_scalar("tolerance", tolerance)
    obs = np.concatenate([left, right], axis=1)
    distinct = np.unique(obs, axis=0).shape[0]
    if distinct < 5:
        raise DegenerateConfiguration(
            f"left_mm/right_mm: only {distinct} distinct point pair(s) among {n}; at least 5 "
            "different points are needed"
        )
    Q = 1.0 / W
    pL, pR = _vectors(obs, focal, pp)
    f_mean = float(focal.mean())
    rot_vpv, parallax_rms = _rotation_only(pL, pR, Q, f_mean)
    if parallax_rms <= 1e-9 * f_mean:
        raise DegenerateConfiguration(
            f"left_mm/right_mm: no parallax (RMS {parallax_rms:.3g} mm after the best pure "
            "rotation): the rays of the two images differ only by a rotation, so the pair has "
            "no base (zero base, or the camera only rotated)"
        )

    method, refined, errors, start_cost = _solve(obs, Q, focal, pp, int(max_iterations), tol)
    dof = n - 5
    if dof > 0:  # a failed refinement is judged by its best start's Sampson cost
        _check_parallax(rot_vpv, refined[0].vpv if refined else start_cost, n)
    if not refined:
        if errors:
            raise errors[0]
        raise DegenerateConfiguration(
            "relative orientation: no solution with every point in front of both images"
        )
    best, others = _choose(refined, Q, focal)
    variance_factor = best.vpv / dof if dof > 0 else 1.0
    R = best.rotation
    b = best.base

    pLa, pRa = _vectors(obs + best.corrections, focal, pp)
    mu, _ = _depths(pLa, pRa, R, b)
    reach = float(np.max(np.abs(mu) * np.linalg.norm(pLa, axis=1)))
    inter = intersect(
        image_mm=np.concatenate([left, right]),
        point_index=np.concatenate([np.arange(n), np.arange(n)]),
        image_index=np.repeat(np.array([0, 1]), n),
        position=np.stack([np.zeros(3), b]),
        rotation=np.stack([np.eye(3), R]),
        focal_mm=focal,
        principal_point_mm=pp,
        weights=np.concatenate([W[:, :2], W[:, 2:]]),
        tolerance_m=1e-12 * max(1.0, reach),
        max_iterations=50,
    )

    omega, phi, kappa = angles_from_matrix(R)
    angles = np.array([float(omega), float(phi), float(kappa)])
    # (delta, t) -> (omega, phi, kappa, t): R^T dR/da = [g_a]x, so delta = G d(angles).
    G = np.stack([_vee(R.T @ dR) for dR in rotation_derivatives(*angles)], axis=1)
    J = np.zeros((5, 5))
    J[:3, :3] = np.linalg.inv(G)
    J[3:, 3:] = np.eye(2)
    cof = J @ np.linalg.inv(best.normal) @ J.T
    cof = 0.5 * (cof + cof.T)
    return RelativeOrientationResult(
        rotation=readonly(R),
        position=readonly(b),
        angles=readonly(angles),
        model_points=readonly(inter.points),
        residuals=readonly(-best.corrections),
        sigma0=float(np.sqrt(best.vpv / dof)) if dof > 0 else float("nan"),
        dof=dof,
        cofactor=readonly(cof),
        covariance=readonly(variance_factor * cof),
        base_tangents=readonly(best.tangents),
        iterations=best.iterations,
        method=method,
        alternatives=tuple((readonly(o.rotation), readonly(o.base)) for o in others),
    )


def _solve(
    obs: FloatArray,
    Q: FloatArray,
    focal: FloatArray,
    pp: FloatArray,
    max_iterations: int,
    tolerance: float,
) -> tuple[Method, list[_Refined], list[PhotogrammetryError], float]:
    """Start values and their refinement (module notes, steps 1 and 2).

    Returns the method that gave the starts, the refined solutions with every point in front
    (best first), the errors of the starts that failed, and the smallest Sampson cost of a
    start.
    """
    n = obs.shape[0]
    pL, pR = _vectors(obs, focal, pp)
    uL = pL / -focal[0]
    uR = pR / -focal[1]
    errors: list[PhotogrammetryError] = []
    start_cost = float("inf")
    if n >= 8:
        E8 = _eight_point(uL, uR)
        if E8 is not None:
            Rc, bc, _ = _best_decomposition(E8[None], pL, pR)
            start_cost = float(_sampson_cost(pL, pR, Rc, bc, Q).min())
            refined, errors = _refine_all(obs, Q, focal, pp, Rc, bc, max_iterations, tolerance)
            if refined:
                return "eight-point", refined, errors, start_cost
    subsets = _subsets(n)
    Es = _five_point(uL[subsets], uR[subsets])
    if Es.shape[0] == 0:
        errors.append(
            DegenerateConfiguration(
                "relative orientation: the five-point solver found no real solution "
                "(degenerate point layout)"
            )
        )
        return "five-point", [], errors, start_cost
    Rc, bc, count = _best_decomposition(Es, pL, pR)
    cost = _sampson_cost(pL, pR, Rc, bc, Q)
    start_cost = min(start_cost, float(cost.min()))
    order = np.lexsort((cost, -count))
    Rc, bc = _distinct(Rc[order], bc[order])
    keep = Rc.shape[0] if n == 5 else MAX_REFINED
    refined, errors5 = _refine_all(
        obs, Q, focal, pp, Rc[:keep], bc[:keep], max_iterations, tolerance
    )
    refined.sort(key=lambda r: r.vpv)
    return "five-point", refined, errors + errors5, start_cost


def _vee(S: FloatArray) -> FloatArray:
    v: FloatArray = np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2.0
    return v


def _rotation_only(pL: FloatArray, pR: FloatArray, Q: FloatArray, f: float) -> tuple[float, float]:
    """Weighted square sum and RMS parallax (mm) of the best pure rotation ``u_L = R u_R``.

    Wahba's problem by SVD (Kabsch; Markley, J. Astronaut. Sci. 36, 1988) on the unit rays.
    Each point's angular misfit ``theta`` is weighted by the inverse of its variance,
    approximated as ``sigma_L^2 / |p_L|^2 + sigma_R^2 / |p_R|^2`` per component (exact across
    the radius, an overestimate along it), so that the sum ``Omega_0`` has about ``2 n - 3``
    degrees of freedom under a pure rotation. The RMS parallax is ``f theta`` in mm.
    """
    nL = np.linalg.norm(pL, axis=1)
    nR = np.linalg.norm(pR, axis=1)
    uL = pL / nL[:, None]
    uR = pR / nR[:, None]
    var = 0.5 * (Q[:, 0] + Q[:, 1]) / nL**2 + 0.5 * (Q[:, 2] + Q[:, 3]) / nR**2
    K = (uL / var[:, None]).T @ uR
    U, _, Vt = np.linalg.svd(K)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    Rr = U @ D @ Vt
    theta2 = np.sum(np.cross(uL, uR @ Rr.T) ** 2, axis=1)
    return float(np.sum(theta2 / var)), float(f * np.sqrt(np.mean(theta2)))


def _check_parallax(rot_vpv: float, vpv: float, n: int) -> None:
    """Raise unless the base is significant: F-test of a pure rotation against the orientation.

    ``F = ((Omega_0 - Omega) / (n + 2)) / (Omega / (n - 5))`` compares the rotation-only fit
    (redundancy ``2 n - 3``) with the relative orientation (redundancy ``n - 5``); under "no
    base" it follows F(n + 2, n - 5) (Koch, "Parameter Estimation and Hypothesis Testing in
    Linear Models", sec. 4.2). The base counts as determined when ``F`` exceeds its
    ``1 - PARALLAX_ALPHA`` quantile, at most ``PARALLAX_F_CAP``.
    """
    crit = min(float(f_distribution.ppf(1.0 - PARALLAX_ALPHA, n + 2, n - 5)), PARALLAX_F_CAP)
    F = ((rot_vpv - vpv) / (n + 2)) / (vpv / (n - 5)) if vpv > 0 else float("inf")
    if not crit < F:
        raise DegenerateConfiguration(
            "left_mm/right_mm: no measurable parallax: a pure rotation of the camera fits the "
            f"rays nearly as well (F = {F:.3g} <= {crit:.3g}, the critical value of "
            f"F({n + 2}, {n - 5})); the base is not determined (zero base or a rotating camera)"
        )


def _distinct(R: FloatArray, b: FloatArray, tol: float = 1e-6) -> tuple[FloatArray, FloatArray]:
    """Drop repeated ``(R, b)`` candidates, keeping the first of each (the order is kept)."""
    keep: list[int] = []
    for i in range(R.shape[0]):  # loop over candidates, not points
        if all(np.abs(R[i] - R[j]).max() > tol or np.abs(b[i] - b[j]).max() > tol for j in keep):
            keep.append(i)
    return R[keep], b[keep]


def _refine_all(
    obs: FloatArray,
    Q: FloatArray,
    focal: FloatArray,
    pp: FloatArray,
    Rc: FloatArray,
    bc: FloatArray,
    max_iterations: int,
    tolerance: float,
) -> tuple[list[_Refined], list[PhotogrammetryError]]:
    """Refine each candidate; keep those that converge with every point in front of both images."""
    out: list[_Refined] = []
    errors: list[PhotogrammetryError] = []
    for R0, b0 in zip(Rc, bc, strict=True):  # loop over a few candidates
        try:
            r = _refine(obs, Q, focal, pp, R0, b0, max_iterations, tolerance)
        except (DegenerateConfiguration, NoConvergence) as exc:
            errors.append(exc)
            continue
        pL, pR = _vectors(obs + r.corrections, focal, pp)
        front = _in_front(pL, pR, r.rotation, r.base)
        if not np.all(front):
            bad = int(np.argwhere(~front)[0][0])
            errors.append(
                DegenerateConfiguration(
                    f"relative orientation: point {bad} lies behind an image in the best "
                    "solution found"
                )
            )
            continue
        out.append(r)
    return out, errors


def _choose(
    refined: list[_Refined], Q: FloatArray, focal: FloatArray
) -> tuple[_Refined, list[_Refined]]:
    """The solution with the smallest ``v'Pv``; exact ties broken by the smallest rotation angle.

    Returns the chosen solution and the other distinct ones that fit as well.
    """
    vpv = np.array([r.vpv for r in refined])
    best = float(vpv.min())
    # "fits as well": within rounding of an exact fit, or within 1e-9 relative of the best.
    size = float(np.sum(np.max(focal) ** 2 / Q))
    tie = vpv <= best * (1.0 + 1e-9) + 1e-20 * size
    tied: list[_Refined] = []
    for r, t in zip(refined, tie, strict=True):  # loop over a few candidates
        if t and all(
            np.abs(r.rotation - o.rotation).max() > 1e-6 or np.abs(r.base - o.base).max() > 1e-6
            for o in tied
        ):
            tied.append(r)
    tied.sort(key=lambda r: _rotation_angle(r.rotation))
    return tied[0], tied[1:]
