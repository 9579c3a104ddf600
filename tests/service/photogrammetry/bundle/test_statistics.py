"""Statistics of the adjustment on plain arrays (service.photogrammetry.bundle.statistics).

References: small weighted linear least-squares problems with their closed forms (the cofactor
matrix ``(A'PA)^-1``, the residual cofactor ``Q_vv = P^-1 - A Q A'``, the redundancy ``n - u``),
the pseudo-inverse of a rank-deficient normal matrix, scipy's normal quantile, and brute-force
correlations computed from the covariance of explicit linear functions.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.stats import norm

from service.photogrammetry.bundle.statistics import (
    calibration_correlations,
    cofactor_matrix,
    consider_covariance,
    direct_redundancy_numbers,
    intersected_point_covariances,
    normalized_residuals,
    redundancy_numbers,
    snooping_critical_value,
    snooping_rejections,
)
from service.photogrammetry.errors import DegenerateConfiguration, ShapeMismatch


def _linear_problem(seed: int, m: int = 40, u: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Design matrix ``A`` (m, u) and a priori sigmas (m,) of a weighted linear problem."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(m, u)), rng.uniform(0.5, 2.0, m)


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    B = rng.normal(size=(n, n + 3))
    out: np.ndarray = B @ B.T / n
    return out


# ----------------------------------------------------------------------------------------------
# Data snooping.


def test_snooping_critical_value() -> None:
    assert snooping_critical_value(n_tests=1) == pytest.approx(3.2905, abs=1e-4)
    # Bonferroni: alpha / (2 n) in each tail.
    assert snooping_critical_value(n_tests=1000, alpha=0.001) == pytest.approx(4.8916, abs=1e-4)
    assert snooping_critical_value(n_tests=1000, critical_value=4.0) == 4.0
    with pytest.raises(ShapeMismatch, match="alpha"):
        snooping_critical_value(n_tests=10, alpha=1.5)


@pytest.mark.parametrize("n", [1, 7, 1000, 10**6])
@pytest.mark.parametrize("alpha", [0.001, 0.01, 0.05])
def test_snooping_critical_value_is_the_bonferroni_normal_quantile(n: int, alpha: float) -> None:
    """``max(3.29, Phi^-1(1 - alpha / (2 n)))``: against scipy.stats.norm to 1e-9 (isf, the
    same tail) and 1e-6 (ppf of ``1 - p``, which loses the digits of a small ``p``)."""
    p = alpha / (2 * n)
    c = snooping_critical_value(n_tests=n, alpha=alpha)
    assert c == pytest.approx(max(3.29, float(norm.isf(p))), rel=1e-9)
    assert c == pytest.approx(max(3.29, float(norm.ppf(1.0 - p))), abs=1e-6)
    # No test (n_tests 0) counts as one.
    assert snooping_critical_value(n_tests=0, alpha=alpha) == snooping_critical_value(
        n_tests=1, alpha=alpha
    )


def test_snooping_rejections_largest_first_one_per_point() -> None:
    w = np.array([[0.5, 9.0], [8.0, 1.0], [0.1, 6.0], [3.0, 0.0], [4.0, 0.5]])
    point = np.array([0, 0, 1, 2, 3])
    no_ctrl = np.zeros((0, 3))
    # Observation 1 shares point 0 with the larger 0; 4 is below half the largest (4 < 4.5).
    assert snooping_rejections(w, no_ctrl, point, 3.5, 10) == (None, [0, 2])
    assert snooping_rejections(w, no_ctrl, point, 3.5, 1) == (None, [0])
    # Nothing above the critical value.
    assert snooping_rejections(w, no_ctrl, point, 9.5, 10) == (None, [])
    # A control point with the largest residual of all goes alone.
    wc = np.array([[0.0, 1.0, 0.0], [0.0, -12.0, 2.0]])
    assert snooping_rejections(w, wc, point, 3.5, 10) == (1, [])
    assert snooping_rejections(np.zeros((0, 2)), wc, point[:0], 3.5, 10) == (1, [])
    assert snooping_rejections(w, wc * 0.5, point, 3.5, 10) == (None, [0, 2])


# ----------------------------------------------------------------------------------------------
# Cofactor matrices.


def test_cofactor_matrix_is_the_inverse_normal_matrix() -> None:
    """``Q = (A'PA)^-1`` to 1e-10 (a well-conditioned 5 x 5 problem); held parameters zero."""
    A, sig = _linear_problem(1)
    P = np.diag(1.0 / sig**2)
    N = A.T @ P @ A
    expect = np.linalg.inv(N)
    Q = cofactor_matrix(N.copy())
    assert_allclose(Q, expect, rtol=1e-10, atol=1e-14)
    assert_allclose(Q, Q.T, rtol=0, atol=0)
    held = np.array([False, True, False, False, True])
    Qh = cofactor_matrix(N.copy(), held=held)
    assert_allclose(Qh[np.ix_(~held, ~held)], expect[np.ix_(~held, ~held)], rtol=1e-10)
    assert not Qh[held].any()
    assert not Qh[:, held].any()
    with pytest.raises(DegenerateConfiguration, match="singular here"):
        cofactor_matrix(np.zeros((3, 3)), singular_message="singular here")


def test_cofactor_matrix_under_inner_constraints_is_the_pseudo_inverse() -> None:
    """A levelling-like network with a datum defect of 1 (only height differences observed):
    with the constraints ``G = H`` the normalised null space, Koch's
    ``(N + GG')^-1 - H (H'GG'H)^-1 H'`` is the pseudo-inverse ``N^+`` (to 1e-10)."""
    rng = np.random.default_rng(2)
    u = 6
    pairs = [(i, j) for i in range(u) for j in range(i + 1, u) if rng.uniform() < 0.8]
    A = np.zeros((len(pairs), u))
    for row, (i, j) in enumerate(pairs):
        A[row, i], A[row, j] = -1.0, 1.0
    w = rng.uniform(0.5, 2.0, len(pairs))
    N = A.T @ (w[:, None] * A)
    G = np.full((u, 1), 1.0 / np.sqrt(u))
    Q = cofactor_matrix(N.copy(), inner=(G, G))
    assert_allclose(Q, np.linalg.pinv(N), atol=1e-10)
    assert_allclose(G.T @ Q, 0.0, atol=1e-12)
    with pytest.raises(DegenerateConfiguration):
        cofactor_matrix(N.copy())


def test_consider_covariance_carries_the_prior_of_a_held_parameter() -> None:
    """Parameters ``x = (e1, e2, e3, q0, q1, q2)``, ``q1`` held at a prior known to ``s`` and
    ``q2`` held exactly: ``e = (A_e'A_e)^-1 A_e'(y - a_q1 q1)`` moves by ``g = -(A_e'A_e)^-1
    A_e' a_q1`` per unit of ``q1``, so ``Cov(e) = Q + s^2 g g'``, ``Cov(e, q1) = s^2 g``,
    ``Var(q1) = s^2`` (to 1e-12)."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(30, 6))
    N = A.T @ A
    est = np.array([0, 1, 2, 3])
    Q = np.zeros((6, 6))
    Q[np.ix_(est, est)] = np.linalg.inv(N[np.ix_(est, est)])
    off = np.array([1, 2])  # positions of q1, q2 in the block of q (offset 3)
    border = (off, N[:3][:, 3 + off], N[3:][:, 3 + off])
    s = 0.7
    sd = np.array([[0.0, s, 0.0]])
    C = consider_covariance(Q, border, 3, sd)
    g = -np.linalg.solve(N[np.ix_(est, est)], A[:, est].T @ A[:, 4])
    expect = np.zeros((6, 6))
    expect[np.ix_(est, est)] = Q[np.ix_(est, est)] + s**2 * np.outer(g, g)
    expect[est, 4] = expect[4, est] = s**2 * g
    expect[4, 4] = s**2
    assert_allclose(C, expect, atol=1e-12)
    # Nothing held out, or nothing with a prior: the cofactor matrix as it is.
    assert consider_covariance(Q, None, 3, sd) is Q
    assert consider_covariance(Q, border, 3, np.zeros((1, 3))) is Q


def test_intersected_point_covariances_match_the_dense_propagation() -> None:
    """Two points seen in three images, each image with 4 parameters of covariance ``Q``:
    ``X = N_p^-1 A_p'(l - A_e e)``, so ``Cov(X) = sigma0^2 (N_p^-1 + J A_e Q A_e' J')`` with
    ``J = N_p^-1 A_p'`` over the point's stacked rows (to 1e-10)."""
    rng = np.random.default_rng(4)
    n_img, p = 3, 4
    point = np.array([0, 0, 0, 1, 1, 1, 1])
    image = np.array([0, 1, 2, 0, 1, 2, 2])
    m = point.size
    Ae = rng.normal(size=(m, 2, p))
    Ap = rng.normal(size=(m, 2, 3))
    parameters = np.arange(n_img * p).reshape(n_img, p)
    Q = _spd(rng, n_img * p)
    sigma0 = 1.3
    out = intersected_point_covariances(Ae, Ap, point, image, parameters, Q, sigma0, 2)
    for j in range(2):
        rows = np.flatnonzero(point == j)
        Apj = Ap[rows].reshape(-1, 3)
        Aej = np.zeros((2 * rows.size, n_img * p))
        for t, o in enumerate(rows):
            Aej[2 * t : 2 * t + 2, parameters[image[o]]] = Ae[o]
        Npi = np.linalg.inv(Apj.T @ Apj)
        J = Npi @ Apj.T
        assert_allclose(out[j], sigma0**2 * (Npi + J @ Aej @ Q @ Aej.T @ J.T), rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# Redundancy numbers and normalised residuals.


def test_redundancy_numbers_are_the_diagonal_of_qvv_p_and_sum_to_the_redundancy() -> None:
    """``r_i = (Q_vv P)_ii`` with ``Q_vv = P^-1 - A Q A'`` (to 1e-12 each), summing to
    ``n - u`` (to 1e-9)."""
    A, sig = _linear_problem(5, m=40, u=5)
    Aw = A / sig[:, None]
    Q = np.linalg.inv(Aw.T @ Aw)
    r = redundancy_numbers(np.einsum("ij,jk,ik->i", Aw, Q, Aw))
    P = np.diag(1.0 / sig**2)
    Qvv = np.linalg.inv(P) - A @ Q @ A.T
    assert_allclose(r, np.diag(Qvv @ P), atol=1e-12)
    assert r.sum() == pytest.approx(40 - 5, abs=1e-9)
    assert np.all((r > 0) & (r <= 1))
    # Rounding beyond [0, 1] is clipped.
    assert_allclose(redundancy_numbers(np.array([1.0 + 1e-15, -1e-15])), [1e-12, 1.0])


def test_direct_redundancy_numbers_agree_with_the_full_redundancy_numbers() -> None:
    """Observations ``y = B x`` and direct observations ``x_i`` with sigmas ``s_i`` (one not
    observed): the direct rows' ``1 - (A Q A'P)_ii`` equal ``1 - Q_ii / s_i^2`` (to 1e-12)."""
    rng = np.random.default_rng(6)
    B = rng.normal(size=(12, 3))
    s = np.array([0.3, np.inf, 2.0])
    fin = np.isfinite(s)
    A = np.vstack([B, np.eye(3)[fin]])
    sig = np.concatenate([np.ones(12), s[fin]])
    Aw = A / sig[:, None]
    Q = np.linalg.inv(Aw.T @ Aw)
    r_full = redundancy_numbers(np.einsum("ij,jk,ik->i", Aw, Q, Aw))
    r = direct_redundancy_numbers(np.diag(Q), s)
    assert_allclose(r[fin], r_full[12:], atol=1e-12)
    assert r[~fin] == 0.0


def test_normalized_residuals_are_standard_normal() -> None:
    """2000 noisy replicas of a linear problem with known sigmas: ``w = v / sqrt(r)`` (sigma0
    the a priori 1) has unit variance at each observation (mean over observations within 0.02,
    each within 5 standard errors ``sqrt(2 / 2000)``); untested where ``r <= 1e-6``."""
    A, sig = _linear_problem(7, m=30, u=6)
    Aw = A / sig[:, None]
    Q = np.linalg.inv(Aw.T @ Aw)
    r = redundancy_numbers(np.einsum("ij,jk,ik->i", Aw, Q, Aw))
    rng = np.random.default_rng(8)
    e = rng.normal(size=(2000, 30))  # whitened noise
    v = e - e @ Aw @ Q @ Aw.T  # whitened residuals (I - H) e
    w = normalized_residuals(v, 1.0, r[None, :])
    var = (w**2).mean(axis=0)
    assert abs(var.mean() - 1.0) < 0.02
    assert np.all(np.abs(var - 1.0) < 5 * np.sqrt(2 / 2000))
    assert_allclose(normalized_residuals(np.array([2.0, 2.0]), 2.0, np.array([0.25, 1e-7])), [2, 0])


# ----------------------------------------------------------------------------------------------
# Calibration correlations.


def test_calibration_correlations_match_brute_force() -> None:
    """Three images of one camera (6 exterior elements each) and 8 calibration parameters, 6
    of them estimated: correlations, condition number and the correlations with the images'
    mean exterior elements from the covariance ``T Q T'`` of the explicit linear functions
    (to 1e-12)."""
    rng = np.random.default_rng(9)
    k = 3
    Q = _spd(rng, 6 * k + 8)
    mask = np.array([[True, True, True, True, False, True, True, False]])
    cc = calibration_correlations(Q, k, np.zeros(k, dtype=np.int64), mask)
    q = 6 * k + np.arange(8)
    est = mask[0]
    sd = np.sqrt(np.diag(Q)[q])
    assert_allclose(cc.sd_cofactor[0], np.where(est, sd, 0.0), rtol=1e-14)
    R = Q[np.ix_(q, q)] / np.outer(sd, sd)
    assert_allclose(cc.corr[0][np.ix_(est, est)], R[np.ix_(est, est)], atol=1e-12)
    assert not cc.corr[0][~est].any()
    assert cc.condition[0] == pytest.approx(np.linalg.cond(R[np.ix_(est, est)]), rel=1e-9)
    # Means of each exterior element over the images: rows of T.
    T = np.zeros((6 + 8, 6 * k + 8))
    for e in range(6):
        T[e, 6 * np.arange(k) + e] = 1.0 / k
    T[6:, q] = np.eye(8)
    C = T @ Q @ T.T
    s = np.sqrt(np.diag(C))
    expect = C[6:, :6] / np.outer(s[6:], s[:6])
    assert_allclose(cc.with_mean[0][est], expect[est], atol=1e-12)
    # Single images: the largest |correlation| of each parameter with one image's element.
    single = Q[np.ix_(q, np.arange(6 * k))] / np.outer(sd, np.sqrt(np.diag(Q)[: 6 * k]))
    for p in np.flatnonzero(est):
        best = int(np.argmax(np.abs(single[p])))
        assert (cc.image[0, p], cc.image_element[0, p]) == divmod(best, 6)
        assert cc.with_image[0, p] == pytest.approx(single[p, best], abs=1e-12)
    assert cc.images.tolist() == [k]
