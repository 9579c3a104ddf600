"""Statistics of a least-squares adjustment, on plain arrays: cofactor matrices and their
propagation, redundancy numbers, normalised residuals and data snooping.

The bundle solver (:mod:`.solver`, with :mod:`.linearize` and :mod:`.normal_equations`)
assembles the normal equations and the design rows; this module turns them into the
adjustment's statistics, and :mod:`.variance` uses the same critical value for its trimmed
variance components and control tests.

- Cofactor matrix of the parameters ``Q = N^-1`` (a free network: under inner constraints,
  Koch, "Parameter estimation and hypothesis testing in linear models", 2nd ed. 1999,
  sec. 3.4), with the uncertainty of parameters held at a prior ("consider" parameters:
  Bierman 1977, ch. VIII; Tapley, Schutz & Born 2004, sec. 6.3), and propagated to
  intersected points (Förstner & Wrobel, "Photogrammetric computer vision", 2016, sec. 2.7).
- Redundancy numbers ``r_i = (Q_vv P)_ii = 1 - (A Q A' P)_ii`` (Förstner 1979; Niemeier,
  "Ausgleichungsrechnung", sec. 12.2), which sum to the redundancy ``n - u``.
- Normalised residuals ``w_i = v_i / (sigma0 sqrt(r_i))`` of whitened observations and data
  snooping on them (Baarda 1968; Pope 1976 with the a posteriori sigma0): the critical value
  :func:`snooping_critical_value` and the round's rejections :func:`snooping_rejections`.
- Correlations of the calibration parameters with each other and with the exterior orientation
  (:func:`calibration_correlations`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack
from numpy.typing import NDArray
from scipy.special import ndtri

from .._validate import FloatArray
from ..errors import DegenerateConfiguration, ShapeMismatch

__all__ = [
    "CalibrationCorrelations",
    "calibration_correlations",
    "cofactor_matrix",
    "consider_covariance",
    "direct_redundancy_numbers",
    "intersected_point_covariances",
    "normalized_residuals",
    "redundancy_numbers",
    "snooping_critical_value",
    "snooping_rejections",
]

IntArray = NDArray[np.int64]

#: Redundancy numbers at or below this leave an observation untested (normalised residual 0):
#: it controls nothing, and ``v / sqrt(r)`` would be noise.
UNTESTED_REDUNDANCY = 1e-6


# ----------------------------------------------------------------------------------------------
# Cofactor matrices.


def cofactor_matrix(
    N: FloatArray,
    *,
    inner: tuple[FloatArray, FloatArray] | None = None,
    held: NDArray[np.bool_] | None = None,
    singular_message: str = "normal matrix is singular",
) -> FloatArray:
    """The cofactor matrix ``Q = N^-1`` of the parameters from the normal matrix ``N`` (u, u).

    The inverse comes from the Cholesky factor in place (LAPACK ``dpotrf`` + ``dpotri``:
    ``n^3`` flops, a third of solving for the identity); ``N`` is overwritten.

    Parameters
    ----------
    N : (u, u)
        Symmetric normal matrix ``A' P A`` (positive definite, or semi-definite with its null
        space spanned by ``G`` when ``inner`` is given).
    inner : (G, H), optional
        Inner constraints ``G' dx = 0`` (``G`` (u, d) spanning the datum defect, ``H`` (u, d)
        its counterpart in ``Q``'s space): ``Q = (N + G G')^-1 - H (H' G G' H)^-1 H'`` (Koch
        1999, sec. 3.4), the minimum-trace cofactor of a free network.
    held : (u,) bool, optional
        Parameters held fixed: their rows and columns of ``Q`` are zero.
    singular_message : str
        Message of the :class:`DegenerateConfiguration` raised when ``N`` is not positive
        definite.
    """
    M = N
    if inner is not None:
        G, _ = inner
        M += G @ G.T
    L, info = scipy.linalg.lapack.dpotrf(M, lower=True, overwrite_a=True, clean=False)
    if info == 0:
        Q, info = scipy.linalg.lapack.dpotri(L, lower=True, overwrite_c=True)
    if info != 0:
        raise DegenerateConfiguration(singular_message)
    Q = np.tril(Q) + np.tril(Q, -1).T
    if inner is not None:
        G, H = inner
        HG = H.T @ G
        Q -= H @ np.linalg.solve(HG @ HG.T, H.T)
    if held is not None:
        Q[held, :] = 0.0
        Q[:, held] = 0.0
    out: FloatArray = np.ascontiguousarray(Q)
    return out


def consider_covariance(
    Q: FloatArray,
    border: tuple[IntArray, FloatArray, FloatArray] | None,
    offset: int,
    sd: FloatArray,
) -> FloatArray:
    """The cofactor matrix with the uncertainty of parameters held at their prior
    ("consider" parameters).

    A held parameter ``h`` with prior standard deviation ``s_h`` is a constant of the model
    whose value is only known to ``s_h``; an error ``dh`` in it moves the estimates by
    ``de = -M_ee^-1 M_eh dh = G dh`` (the normal equations ``M``; ``Q = M_ee^-1``), so that
    ``Cov(e) = Q + G S G'``, ``Cov(e, h) = G S``, ``Cov(h) = S`` with ``S = diag(s_h^2)``
    (consider covariance: Bierman, "Factorization methods for discrete sequential
    estimation", 1977, ch. VIII; Tapley, Schutz & Born, "Statistical orbit determination",
    2004, sec. 6.3).

    Parameters
    ----------
    Q : (u, u)
        Cofactor matrix with zero rows and columns at the held parameters.
    border : (idx, B1, B2) or None
        The parameters the system held out (``idx``, positions in the flattened ``sd``) and
        their columns ``M_eh`` of the normal matrix, stacked ``[B1; B2]`` (u, len(idx)).
        None: nothing was held out, ``Q`` is returned.
    offset : int
        Position in ``Q`` of the first parameter of ``sd``'s block.
    sd : array
        Prior standard deviations in cofactor units (divided by sigma0) of the block's
        parameters, 0 where a parameter is estimated or held exactly.
    """
    if border is None:
        return Q
    off_idx, b1, b2 = border
    h = np.flatnonzero(sd.reshape(-1) > 0)
    if not h.size:
        return Q
    cols = np.searchsorted(off_idx, h)
    if np.any(off_idx[np.minimum(cols, off_idx.size - 1)] != h):
        return Q  # a considered parameter that the system did not hold out: nothing to add
    Meh = np.vstack([b1[:, cols], b2[:, cols]])
    P = -(Q @ Meh)
    P[offset + h, np.arange(h.size)] = 1.0
    out: FloatArray = np.ascontiguousarray(Q + (P * sd.reshape(-1)[h] ** 2) @ P.T)
    return out


def intersected_point_covariances(
    Ae: FloatArray,
    Ap: FloatArray,
    point: IntArray,
    image: IntArray,
    parameters: IntArray,
    Q: FloatArray,
    sigma0: float,
    n_points: int,
) -> FloatArray:
    """Covariances (n_points, 3, 3) of points intersected from observations in adjusted images,
    with the images' own uncertainty.

    ``X = X(l, e)`` solves the intersection normal equations ``N_p dX = A_p' l``, so
    ``dX/de_i = -N_p^-1 sum_(o in i) A_p,o' A_e,o`` and, with the point's observations
    independent of the adjustment, ``Q_X = N_p^-1 + sum_(i, i') G_i Q_(i i') G_i'^T``
    (propagation of variances; Förstner & Wrobel, "Photogrammetric computer vision", 2016,
    sec. 2.7), scaled by sigma0^2.

    Parameters
    ----------
    Ae, Ap : (m, 2, p), (m, 2, 3)
        Whitened design rows of the observations with respect to their image's parameters and
        to the point.
    point, image : (m,)
        Point (0 .. n_points - 1) and image of each observation.
    parameters : (images, p)
        Indices in ``Q`` of each image's parameters.
    Q : (u, u)
        Cofactor matrix of the adjustment's parameters.
    sigma0 : float
    n_points : int
    """
    out = np.empty((n_points, 3, 3))
    for j in range(n_points):
        rows = np.flatnonzero(point == j)
        Np = np.einsum("oki,okj->ij", Ap[rows], Ap[rows])
        Npi = np.linalg.inv(Np)
        images = np.unique(image[rows])
        G = [
            -Npi @ np.einsum("oki,okj->ij", Ap[rows][image[rows] == i], Ae[rows][image[rows] == i])
            for i in images
        ]
        idx = parameters[images].ravel()
        Gm = np.concatenate(G, axis=1)  # (3, p t)
        out[j] = sigma0**2 * (Npi + Gm @ Q[np.ix_(idx, idx)] @ Gm.T)
    return out


# ----------------------------------------------------------------------------------------------
# Redundancy numbers and normalised residuals.


def redundancy_numbers(aqa: FloatArray) -> FloatArray:
    """Redundancy numbers ``r_i = 1 - (A Q A' P)_ii`` of whitened observations from the
    diagonal ``aqa`` of ``A Q A'`` (whitened design rows ``A``, so ``P = I``), clipped to
    ``[1e-12, 1]`` against rounding (Förstner 1979; Niemeier, "Ausgleichungsrechnung",
    sec. 12.2). They sum to the redundancy ``n - u``."""
    out: FloatArray = np.clip(1.0 - aqa, 1e-12, 1.0)
    return out


def direct_redundancy_numbers(q: FloatArray, sigma: FloatArray) -> FloatArray:
    """Redundancy numbers ``r = 1 - q / sigma^2`` of direct observations of parameters with
    cofactors ``q`` (the diagonal of their ``Q``, a priori unit variance) and a priori sigmas
    ``sigma`` (``R = I - A Q A' P`` with ``A`` selecting the parameters; Förstner 1979); 0
    where ``sigma`` is not finite (not observed)."""
    fin = np.isfinite(sigma)
    out: FloatArray = np.where(fin, 1.0 - q / np.where(fin, sigma, 1.0) ** 2, 0.0)
    return out


def normalized_residuals(v: FloatArray, sigma0: float, r: FloatArray) -> FloatArray:
    """Normalised residuals ``w = v / (sigma0 sqrt(r))`` of whitened residuals ``v`` with
    redundancy numbers ``r`` (Baarda 1968; Pope 1976 with the a posteriori ``sigma0``); 0 where
    ``r <= 1e-6`` (:data:`UNTESTED_REDUNDANCY`)."""
    w = v / (sigma0 * np.sqrt(np.maximum(r, 1e-12)))
    out: FloatArray = np.where(r > UNTESTED_REDUNDANCY, w, 0.0)
    return out


# ----------------------------------------------------------------------------------------------
# Data snooping.


def snooping_critical_value(
    *, n_tests: int, alpha: float = 0.001, critical_value: float | None = None
) -> float:
    """The critical value of data snooping's normalised residuals.

    ``critical_value`` when given; otherwise the two-sided standard normal quantile of
    ``alpha`` divided among the ``n_tests`` one-dimensional tests (Bonferroni), and never below
    3.29 (Baarda 1968's ``alpha_0 = 0.001``): ``max(3.29, -Phi^-1(alpha / (2 n_tests)))``.
    One function for the solver's rounds, the trimmed variance components and the control
    points' component tests (:mod:`.variance`).

    Parameters
    ----------
    n_tests : int
        Number of normalised residuals tested (observation components).
    alpha : float
        Family-wise significance level, in (0, 1).
    critical_value : float, optional
        A fixed critical value that overrides the computed one.
    """
    if critical_value is not None:
        return float(critical_value)
    if not 0.0 < alpha < 1.0:
        raise ShapeMismatch(f"alpha: must be in (0, 1), got {alpha}")
    return max(3.29, float(-ndtri(alpha / (2 * max(int(n_tests), 1)))))


def snooping_rejections(
    w: FloatArray, w_control: FloatArray, point: IntArray, critical: float, most: int
) -> tuple[int | None, list[int]]:
    """One round of data snooping: the observations to reject.

    The largest absolute normalised residual is taken when it exceeds ``critical``; when it is
    a control point's, that point alone. Otherwise the image observations above ``critical``
    in decreasing order, one per point (a blunder smears onto its point's other rays), while
    at least half the largest (much smaller ones may be smearing of the large ones: they are
    tested again in the next round), at most ``most``.

    Parameters
    ----------
    w : (m, 2)
        Normalised residuals of the image observations.
    w_control : (c, 3)
        Normalised residuals of the control points' coordinates.
    point : (m,)
        The point of each image observation.
    critical : float
        Critical value (:func:`snooping_critical_value`).
    most : int
        Largest number of image observations to reject.

    Returns
    -------
    control, observations : int or None, list of int
        The rejected control point (row of ``w_control``), or the rejected image observations
        (rows of ``w``), largest first; ``(None, [])`` when none exceeds ``critical``.
    """
    wi = np.abs(w).max(axis=1) if w.size else np.zeros(0)
    wcm = np.abs(w_control).max(axis=1) if w_control.size else np.zeros(0)
    best_img = float(wi.max(initial=0.0))
    best_ctrl = float(wcm.max(initial=0.0))
    if max(best_img, best_ctrl) <= critical:
        return None, []
    if best_ctrl > best_img:
        return int(np.argmax(wcm)), []
    out: list[int] = []
    taken: set[int] = set()
    for a in np.argsort(-wi):
        if wi[a] <= critical or len(out) >= most:
            break
        j = int(point[a])
        if j in taken:
            continue
        if out and wi[a] < 0.5 * best_img:
            break
        taken.add(j)
        out.append(int(a))
    return None, out


# ----------------------------------------------------------------------------------------------
# Self-calibration: correlations.


@dataclass(frozen=True)
class CalibrationCorrelations:
    """Standard deviations and correlations of each camera's calibration parameters
    (:func:`calibration_correlations`); ``c`` cameras, 8 parameters, 6 exterior elements.

    Attributes
    ----------
    sd_cofactor : (c, 8)
        ``sqrt(Q_qq)`` of the estimated parameters, 0 elsewhere.
    estimated : (c, 8) bool
        Estimated parameters with a positive cofactor.
    corr : (c, 8, 8)
        Correlation matrix among the estimated parameters (0 elsewhere).
    condition : (c,)
        Condition number of that correlation matrix (1 with fewer than two parameters).
    images : (c,)
        Number of the camera's images.
    with_mean : (c, 8, 6)
        Correlation of each parameter with the mean of each exterior element over the camera's
        images, clipped to [-1, 1].
    image, image_element : (c, 8) int
        The image (index in the block) and element of the largest absolute correlation with a
        single image's exterior orientation.
    with_image : (c, 8)
        That correlation, clipped to [-1, 1].
    """

    sd_cofactor: FloatArray
    estimated: NDArray[np.bool_]
    corr: FloatArray
    condition: FloatArray
    images: IntArray
    with_mean: FloatArray
    image: IntArray
    image_element: IntArray
    with_image: FloatArray


def calibration_correlations(
    Q: FloatArray, k: int, camera: IntArray, mask: NDArray[np.bool_]
) -> CalibrationCorrelations:
    """Standard deviations, correlations and the correlations with the exterior orientation
    of the calibration parameters, from the cofactor matrix ``Q`` of a block (exterior
    orientation ``0 .. 6k``, 6 per image, then 8 per camera).

    The common part of element ``e`` over the camera's images ``I`` is their mean
    ``h_e = sum_(i in I) e_i / |I|``, so ``cov(q, h_e) = mean_i Q_(q, e_i)`` and
    ``var(h_e) = mean_(i, i') Q_(e_i, e_i')`` (propagation of variances).

    Parameters
    ----------
    Q : (6 k + 8 c, 6 k + 8 c)
    k : int
        Number of images.
    camera : (k,)
        Camera of each image.
    mask : (c, 8) bool
        Estimated parameters.
    """
    c = mask.shape[0]
    sd_cof = np.zeros((c, 8))
    estimated = np.zeros((c, 8), dtype=bool)
    corr = np.zeros((c, 8, 8))
    cond = np.ones(c)
    n_images = np.zeros(c, dtype=np.int64)
    with_mean = np.zeros((c, 8, 6))
    best_image = np.zeros((c, 8), dtype=np.int64)
    best_element = np.zeros((c, 8), dtype=np.int64)
    with_image = np.zeros((c, 8))
    q_eo = np.diagonal(Q)[: 6 * k].reshape(k, 6)
    for ci in range(c):
        q = 6 * k + 8 * ci + np.arange(8)
        Qc = Q[np.ix_(q, q)]
        sd = np.sqrt(np.clip(np.diag(Qc), 0.0, None))
        est = mask[ci] & (sd > 0)
        estimated[ci] = est
        sd_cof[ci] = np.where(est, sd, 0.0)
        D = np.where(est, sd, 1.0)
        corr[ci] = np.where(est[:, None] & est[None, :], Qc / np.outer(D, D), 0.0)
        if est.sum() > 1:
            ev = np.linalg.eigvalsh(corr[ci][np.ix_(est, est)])
            cond[ci] = float(ev[-1] / max(ev[0], 1e-300))
        imgs = np.flatnonzero(camera == ci)
        n_images[ci] = imgs.size
        if not imgs.size or not est.any():
            continue
        eo = 6 * imgs[:, None] + np.arange(6)[None, :]  # (t, 6)
        Qqe = Q[np.ix_(q, eo.ravel())].reshape(8, imgs.size, 6)
        sd_e = np.sqrt(np.clip(q_eo[imgs], 0.0, None))  # (t, 6)
        den = D[:, None, None] * sd_e[None]
        single = np.divide(Qqe, den, out=np.zeros_like(Qqe), where=den > 0)
        var_m = np.array([Q[np.ix_(eo[:, e], eo[:, e])].mean() for e in range(6)])
        sd_m = np.sqrt(np.clip(var_m, 0.0, None))
        den_m = D[:, None] * sd_m[None, :]
        cm = np.divide(Qqe.mean(axis=1), den_m, out=np.zeros((8, 6)), where=den_m > 1e-300)
        with_mean[ci] = np.clip(cm, -1.0, 1.0)
        for p in range(8):
            t, e2 = np.unravel_index(int(np.argmax(np.abs(single[p]))), single[p].shape)
            best_image[ci, p] = imgs[t]
            best_element[ci, p] = e2
            with_image[ci, p] = np.clip(single[p, t, e2], -1.0, 1.0)
    return CalibrationCorrelations(
        sd_cofactor=sd_cof,
        estimated=estimated,
        corr=corr,
        condition=cond,
        images=n_images,
        with_mean=with_mean,
        image=best_image,
        image_element=best_element,
        with_image=with_image,
    )
