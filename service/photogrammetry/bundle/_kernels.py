"""Compiled (numba) passes of the bundle adjustment (private module).

The algebra is that of :mod:`.solver`: whitened design blocks of the collinearity equations
(seed, "Rovnice kolinearity"; CONVENTIONS.md), the normal-matrix blocks ``U`` (image x image,
6 x 6), ``V`` (point x point, 3 x 3) and ``W`` (image x point, one 6 x 3 block per
observation), and the Schur complement ``S = U - W V^-1 W^T`` on the reduced camera system
(Triggs et al., "Bundle adjustment - a modern synthesis", 2000, sec. 6.1; Hartley & Zisserman
app. 6.3). Observations are sorted by point; ``ptr[j]:ptr[j + 1]`` are point ``j``'s.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .._kernels import _solve_sym3
from .._validate import FloatArray

#: Columns of a design row: X0, Y0, Z0, omega, phi, kappa | f, x0, y0, K1, K2, K3, P1, P2 | X, Y, Z
N_EO = 6
N_CAL = 8
N_ROW = N_EO + N_CAL + 3


@njit(cache=True, nogil=True, inline="always")
def _design(
    o: int,
    i: int,
    j: int,
    obs: FloatArray,
    sig: FloatArray,
    C: FloatArray,
    R: FloatArray,
    dR: FloatArray,
    cal: FloatArray,
    r0: FloatArray,
    X: FloatArray,
    A: FloatArray,
    want: bool,
) -> tuple[float, float, float]:
    """Whitened residual of observation ``o`` and (``want``) its design row ``A (2, 17)``.

    Computed image point (CONVENTIONS.md collinearity, plus the self-calibration terms of
    Brown 1971 / Fraser 1997 in radii normalised by ``r0``)::

        xb = -f q1/q3, yb = -f q2/q3,  u = xb/r0, v = yb/r0, p2 = u^2 + v^2
        rad = K1 p2 + K2 p2^2 + K3 p2^3
        x = x0 + xb + r0 (u rad + P1 (p2 + 2u^2) + 2 P2 u v)
        y = y0 + yb + r0 (v rad + P2 (p2 + 2v^2) + 2 P1 u v)

    Derivatives by the exterior orientation and the point pass through ``D = d(x, y)/d(xb, yb)``.
    Returns ``(l_x, l_y, q3)``.
    """
    d0 = X[j, 0] - C[i, 0]
    d1 = X[j, 1] - C[i, 1]
    d2 = X[j, 2] - C[i, 2]
    q0 = R[i, 0, 0] * d0 + R[i, 1, 0] * d1 + R[i, 2, 0] * d2
    q1 = R[i, 0, 1] * d0 + R[i, 1, 1] * d1 + R[i, 2, 1] * d2
    q2 = R[i, 0, 2] * d0 + R[i, 1, 2] * d1 + R[i, 2, 2] * d2
    iq = 1.0 / q2
    a0 = q0 * iq
    a1 = q1 * iq
    f = cal[i, 0]
    xb = -f * a0
    yb = -f * a1
    k1, k2, k3, p1, p2 = cal[i, 3], cal[i, 4], cal[i, 5], cal[i, 6], cal[i, 7]
    rr = r0[i]
    u = xb / rr
    v = yb / rr
    rho2 = u * u + v * v
    rad = k1 * rho2 + k2 * rho2 * rho2 + k3 * rho2 * rho2 * rho2
    dx = rr * (u * rad + p1 * (rho2 + 2 * u * u) + 2 * p2 * u * v)
    dy = rr * (v * rad + p2 * (rho2 + 2 * v * v) + 2 * p1 * u * v)
    sx = 1.0 / sig[o, 0]
    sy = 1.0 / sig[o, 1]
    lx = (obs[o, 0] - (cal[i, 1] + xb + dx)) * sx
    ly = (obs[o, 1] - (cal[i, 2] + yb + dy)) * sy
    if not want:
        return lx, ly, q2
    drad = k1 + 2 * k2 * rho2 + 3 * k3 * rho2 * rho2  # d rad / d rho2
    dru = drad * 2 * u
    drv = drad * 2 * v
    D00 = 1.0 + rad + u * dru + 6 * p1 * u + 2 * p2 * v
    D01 = u * drv + 2 * p1 * v + 2 * p2 * u
    D10 = v * dru + 2 * p2 * u + 2 * p1 * v
    D11 = 1.0 + rad + v * drv + 6 * p2 * v + 2 * p1 * u
    s = -f * iq
    # Undistorted derivatives of (xb, yb), then through D, whitened.
    for c in range(3):
        bx = s * (R[i, c, 0] - a0 * R[i, c, 2])
        by = s * (R[i, c, 1] - a1 * R[i, c, 2])
        A[0, 14 + c] = (D00 * bx + D01 * by) * sx
        A[1, 14 + c] = (D10 * bx + D11 * by) * sy
        A[0, c] = -A[0, 14 + c]
        A[1, c] = -A[1, 14 + c]
    for a in range(3):
        e0 = dR[i, a, 0, 0] * d0 + dR[i, a, 1, 0] * d1 + dR[i, a, 2, 0] * d2
        e1 = dR[i, a, 0, 1] * d0 + dR[i, a, 1, 1] * d1 + dR[i, a, 2, 1] * d2
        e2 = dR[i, a, 0, 2] * d0 + dR[i, a, 1, 2] * d1 + dR[i, a, 2, 2] * d2
        bx = s * (e0 - a0 * e2)
        by = s * (e1 - a1 * e2)
        A[0, 3 + a] = (D00 * bx + D01 * by) * sx
        A[1, 3 + a] = (D10 * bx + D11 * by) * sy
    bx = xb / f
    by = yb / f
    A[0, 6] = (D00 * bx + D01 * by) * sx
    A[1, 6] = (D10 * bx + D11 * by) * sy
    A[0, 7] = sx
    A[1, 7] = 0.0
    A[0, 8] = 0.0
    A[1, 8] = sy
    A[0, 9] = rr * u * rho2 * sx
    A[1, 9] = rr * v * rho2 * sy
    A[0, 10] = rr * u * rho2 * rho2 * sx
    A[1, 10] = rr * v * rho2 * rho2 * sy
    A[0, 11] = rr * u * rho2 * rho2 * rho2 * sx
    A[1, 11] = rr * v * rho2 * rho2 * rho2 * sy
    A[0, 12] = rr * (rho2 + 2 * u * u) * sx
    A[1, 12] = rr * 2 * u * v * sy
    A[0, 13] = rr * 2 * u * v * sx
    A[1, 13] = rr * (rho2 + 2 * v * v) * sy
    return lx, ly, q2


@njit(cache=True, nogil=True)
def linearize(
    obs: FloatArray,
    sig: FloatArray,
    wt: FloatArray,
    oi: np.ndarray,
    op: np.ndarray,
    C: FloatArray,
    R: FloatArray,
    dR: FloatArray,
    cal: FloatArray,
    r0: FloatArray,
    X: FloatArray,
    want_jacobian: bool,
    want_calib: bool,
    o0: int,
    o1: int,
    lres: FloatArray,
    W: FloatArray,
    Wq: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, int]:
    """Whitened residuals ``l = (obs - computed) / sigma`` and the normal-equation blocks.

    Works on observations ``o0:o1`` (a range of whole points, so that threads can share the
    work), writing ``lres (m, 2)``, ``W (m, 6, 3)`` and (``want_calib``) ``Wq (m, 8, 3)`` in
    that range, and returning its own sums ``U (k, 6, 6), V (n, 3, 3), gc (k, 6), gp (n, 3)``,
    the self-calibration blocks per image ``Uq (k, 6, 8)``, ``Uqq (k, 8, 8)``, ``gq (k, 8)``
    and ``behind``, the first observation behind its camera or -1. ``wt`` is the robust (IRLS)
    weight of each observation. ``cal (k, 8)`` holds each image's camera's f, x0, y0, K1, K2,
    K3, P1, P2 and ``r0 (k,)`` its normalising radius (see :func:`_design`).
    """
    k = C.shape[0]
    n = X.shape[0]
    jac = want_jacobian
    kc = k if (jac and want_calib) else 0
    U = np.zeros((k if jac else 0, 6, 6))
    V = np.zeros((n if jac else 0, 3, 3))
    gc = np.zeros((k if jac else 0, 6))
    gp = np.zeros((n if jac else 0, 3))
    Uq = np.zeros((kc, 6, 8))
    Uqq = np.zeros((kc, 8, 8))
    gq = np.zeros((kc, 8))
    behind = -1
    A = np.zeros((2, N_ROW))
    for o in range(o0, o1):
        i = oi[o]
        j = op[o]
        l0, l1, q2 = _design(o, i, j, obs, sig, C, R, dR, cal, r0, X, A, jac)
        if q2 >= 0.0 and behind < 0:
            behind = o
        lres[o, 0] = l0
        lres[o, 1] = l1
        if not jac:
            continue
        w = wt[o]
        for r in range(6):
            gc[i, r] += w * (A[0, r] * l0 + A[1, r] * l1)
            for c in range(r, 6):
                U[i, r, c] += w * (A[0, r] * A[0, c] + A[1, r] * A[1, c])
            for c in range(3):
                W[o, r, c] = w * (A[0, r] * A[0, 14 + c] + A[1, r] * A[1, 14 + c])
        for r in range(3):
            gp[j, r] += w * (A[0, 14 + r] * l0 + A[1, 14 + r] * l1)
            for c in range(r, 3):
                V[j, r, c] += w * (A[0, 14 + r] * A[0, 14 + c] + A[1, 14 + r] * A[1, 14 + c])
        if want_calib:
            for r in range(8):
                ar0 = A[0, 6 + r]
                ar1 = A[1, 6 + r]
                gq[i, r] += w * (ar0 * l0 + ar1 * l1)
                for c in range(8):
                    Uqq[i, r, c] += w * (ar0 * A[0, 6 + c] + ar1 * A[1, 6 + c])
                for c in range(6):
                    Uq[i, c, r] += w * (A[0, c] * ar0 + A[1, c] * ar1)
                for c in range(3):
                    Wq[o, r, c] = w * (ar0 * A[0, 14 + c] + ar1 * A[1, 14 + c])
    if jac:
        for i in range(k):
            for r in range(6):
                for c in range(r):
                    U[i, r, c] = U[i, c, r]
        for j in range(n):
            for r in range(3):
                for c in range(r):
                    V[j, r, c] = V[j, c, r]
    return U, V, gc, gp, Uq, Uqq, gq, behind


@njit(cache=True, nogil=True)
def design_rows(
    obs: FloatArray,
    sig: FloatArray,
    oi: np.ndarray,
    op: np.ndarray,
    C: FloatArray,
    R: FloatArray,
    dR: FloatArray,
    cal: FloatArray,
    r0: FloatArray,
    X: FloatArray,
) -> FloatArray:
    """Whitened design rows ``A_o (m, 2, 17)`` (columns as :data:`N_ROW` documents)."""
    m = oi.shape[0]
    out = np.zeros((m, 2, N_ROW))
    A = np.zeros((2, N_ROW))
    for o in range(m):
        _design(o, oi[o], op[o], obs, sig, C, R, dR, cal, r0, X, A, True)
        out[o] = A
    return out


@njit(cache=True, nogil=True)
def invert_sym3(V: FloatArray) -> tuple[FloatArray, int]:
    """Inverses of symmetric positive definite 3 x 3 blocks; the index of a singular one or -1.

    By the adjugate of :func:`.._kernels._solve_sym3`, singular below ``det < 1e-14 (tr/3)^3``.
    """
    n = V.shape[0]
    out = np.empty((n, 3, 3))
    upper = np.empty(6)
    sol = np.empty(9)
    for j in range(n):
        upper[0], upper[1], upper[2] = V[j, 0, 0], V[j, 0, 1], V[j, 0, 2]
        upper[3], upper[4], upper[5] = V[j, 1, 1], V[j, 1, 2], V[j, 2, 2]
        if not _solve_sym3(upper, 0.0, 0.0, 0.0, sol, 1e-14):
            return out, j
        out[j, 0, 0], out[j, 0, 1], out[j, 0, 2] = sol[3], sol[4], sol[5]
        out[j, 1, 0], out[j, 1, 1], out[j, 1, 2] = sol[4], sol[6], sol[7]
        out[j, 2, 0], out[j, 2, 1], out[j, 2, 2] = sol[5], sol[7], sol[8]
    return out, -1


@njit(cache=True, nogil=True)
def pair_keys(ptr: np.ndarray, oi: np.ndarray, k: int) -> np.ndarray:
    """Block key ``min(i, i') * k + max(i, i')`` of every observation pair of every point."""
    n = ptr.shape[0] - 1
    total = 0
    for j in range(n):
        t = ptr[j + 1] - ptr[j]
        total += t * (t + 1) // 2
    keys = np.empty(total, dtype=np.int64)
    cnt = 0
    for j in range(n):
        for a in range(ptr[j], ptr[j + 1]):
            for b in range(a, ptr[j + 1]):
                i1, i2 = oi[a], oi[b]
                if i1 > i2:
                    i1, i2 = i2, i1
                keys[cnt] = i1 * k + i2
                cnt += 1
    return keys


@njit(cache=True, nogil=True)
def schur(
    U: FloatArray,
    W: FloatArray,
    Vinv: FloatArray,
    gc: FloatArray,
    gp: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
    pair_block: np.ndarray,
    diag_block: np.ndarray,
    n_blocks: int,
    j0: int,
    j1: int,
    cnt0: int,
    with_u: bool,
) -> tuple[FloatArray, FloatArray]:
    """Reduced camera system ``S = U - W V^-1 W^T`` (upper blocks) and ``b = gc - W V^-1 gp``.

    Sums over points ``j0:j1`` only (``cnt0`` is the index of their first observation pair),
    so that threads can each form a part; ``U`` and ``gc`` enter when ``with_u``.
    """
    k = U.shape[0]
    S = np.zeros((n_blocks, 6, 6))
    b = gc.copy() if with_u else np.zeros_like(gc)
    if with_u:
        for i in range(k):
            S[diag_block[i]] += U[i]
    Y = np.empty((6, 3))
    T = np.empty((6, 6))
    cnt = cnt0
    for j in range(j0, j1):
        for a in range(ptr[j], ptr[j + 1]):
            ia = oi[a]
            # Y = W_a V_j^-1
            for r in range(6):
                for c in range(3):
                    Y[r, c] = (
                        W[a, r, 0] * Vinv[j, 0, c]
                        + W[a, r, 1] * Vinv[j, 1, c]
                        + (W[a, r, 2] * Vinv[j, 2, c])
                    )
                b[ia, r] -= Y[r, 0] * gp[j, 0] + Y[r, 1] * gp[j, 1] + Y[r, 2] * gp[j, 2]
            for bb in range(a, ptr[j + 1]):
                ib = oi[bb]
                blk = pair_block[cnt]
                cnt += 1
                # T = Y W_b^T
                for r in range(6):
                    for c in range(6):
                        T[r, c] = (
                            Y[r, 0] * W[bb, c, 0] + Y[r, 1] * W[bb, c, 1] + (Y[r, 2] * W[bb, c, 2])
                        )
                if ia < ib:
                    S[blk] -= T
                elif ia > ib:
                    S[blk] -= T.T
                elif a == bb:
                    S[blk] -= T
                else:
                    S[blk] -= T + T.T
    return S, b


@njit(cache=True, nogil=True)
def schur_calib(
    W: FloatArray,
    Wq: FloatArray,
    Vinv: FloatArray,
    gp: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
    cam: np.ndarray,
    n_cam: int,
    j0: int,
    j1: int,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Self-calibration parts of the Schur complement over points ``j0:j1``.

    Returns the terms to subtract: ``Seq (k, n_cam, 6, 8) = sum W_a V^-1 Wq_b^T``,
    ``Sqq (n_cam, n_cam, 8, 8) = sum Wq_a V^-1 Wq_b^T`` and ``bq (n_cam, 8) = sum Wq V^-1 gp``.
    """
    k = cam.shape[0]
    Seq = np.zeros((k, n_cam, 6, 8))
    Sqq = np.zeros((n_cam, n_cam, 8, 8))
    bq = np.zeros((n_cam, 8))
    Y = np.empty((6, 3))
    Yq = np.empty((8, 3))
    for j in range(j0, j1):
        for a in range(ptr[j], ptr[j + 1]):
            ia = oi[a]
            ca = cam[ia]
            for r in range(6):
                for c in range(3):
                    Y[r, c] = (
                        W[a, r, 0] * Vinv[j, 0, c]
                        + W[a, r, 1] * Vinv[j, 1, c]
                        + (W[a, r, 2] * Vinv[j, 2, c])
                    )
            for r in range(8):
                for c in range(3):
                    Yq[r, c] = (
                        Wq[a, r, 0] * Vinv[j, 0, c]
                        + Wq[a, r, 1] * Vinv[j, 1, c]
                        + (Wq[a, r, 2] * Vinv[j, 2, c])
                    )
                bq[ca, r] += Yq[r, 0] * gp[j, 0] + Yq[r, 1] * gp[j, 1] + Yq[r, 2] * gp[j, 2]
            for bb in range(ptr[j], ptr[j + 1]):
                cb = cam[oi[bb]]
                for r in range(6):
                    for c in range(8):
                        Seq[ia, cb, r, c] += (
                            Y[r, 0] * Wq[bb, c, 0] + Y[r, 1] * Wq[bb, c, 1] + Y[r, 2] * Wq[bb, c, 2]
                        )
                for r in range(8):
                    for c in range(8):
                        Sqq[ca, cb, r, c] += (
                            Yq[r, 0] * Wq[bb, c, 0]
                            + Yq[r, 1] * Wq[bb, c, 1]
                            + Yq[r, 2] * Wq[bb, c, 2]
                        )
    return Seq, Sqq, bq


@njit(cache=True, nogil=True)
def back_substitute(
    W: FloatArray,
    Wq: FloatArray,
    Vinv: FloatArray,
    gp: FloatArray,
    dc: FloatArray,
    dq: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
) -> FloatArray:
    """Point updates ``dp_j = V_j^-1 (gp_j - sum_a (W_a^T dc_(i_a) + Wq_a^T dq_(i_a)))``.

    ``dq (k, 8)`` is each image's camera's self-calibration update (empty: none).
    """
    n = ptr.shape[0] - 1
    dp = np.empty((n, 3))
    t = np.empty(3)
    calib = dq.shape[0] > 0
    for j in range(n):
        for c in range(3):
            t[c] = gp[j, c]
        for a in range(ptr[j], ptr[j + 1]):
            i = oi[a]
            for c in range(3):
                s = 0.0
                for r in range(6):
                    s += W[a, r, c] * dc[i, r]
                if calib:
                    for r in range(8):
                        s += Wq[a, r, c] * dq[i, r]
                t[c] -= s
        for c in range(3):
            dp[j, c] = Vinv[j, c, 0] * t[0] + Vinv[j, c, 1] * t[1] + Vinv[j, c, 2] * t[2]
    return dp


@njit(cache=True, nogil=True)
def point_covariances(
    W: FloatArray,
    Vinv: FloatArray,
    Q: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
    ridx: np.ndarray,
) -> FloatArray:
    """``Q_pp,j = V_j^-1 + V_j^-1 (sum_(a, b) W_a^T Q_(r_a, r_b) W_b) V_j^-1``.

    ``Q`` is the dense inverse of the reduced system, ``W (m, R, 3)`` the reduced-parameter x
    point blocks of each observation and ``ridx (k, R)`` the reduced parameters of each image
    (its exterior orientation and, with self-calibration, its camera's parameters); Triggs et
    al. 2000, sec. 6.1, the covariance of the eliminated parameters.
    """
    n = ptr.shape[0] - 1
    R = ridx.shape[1]
    out = np.empty((n, 3, 3))
    M = np.empty((3, 3))
    for j in range(n):
        M[:, :] = 0.0
        for a in range(ptr[j], ptr[j + 1]):
            ia = oi[a]
            for bb in range(ptr[j], ptr[j + 1]):
                ib = oi[bb]
                for r in range(3):
                    for c in range(3):
                        s = 0.0
                        for x in range(R):
                            wa = W[a, x, r]
                            if wa == 0.0:
                                continue
                            row = ridx[ia, x]
                            for y in range(R):
                                s += wa * Q[row, ridx[ib, y]] * W[bb, y, c]
                        M[r, c] += s
        out[j] = Vinv[j] + Vinv[j] @ M @ Vinv[j]
    return out
