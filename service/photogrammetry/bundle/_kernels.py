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

from .._validate import FloatArray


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
    f: FloatArray,
    pp: FloatArray,
    X: FloatArray,
    want_jacobian: bool,
    o0: int,
    o1: int,
    lres: FloatArray,
    W: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int]:
    """Whitened residuals ``l = (obs - proj) / sigma`` and the normal-equation blocks.

    Works on observations ``o0:o1`` (a range of whole points, so that threads can share the
    work), writing ``lres (m, 2)`` and ``W (m, 6, 3)`` in that range and returning its own
    ``U (k, 6, 6), V (n, 3, 3), gc (k, 6), gp (n, 3)`` sums and ``behind``, the index of the
    first observation behind its camera or -1. ``wt`` is the robust (IRLS) weight of each
    observation. Without ``want_jacobian`` only ``lres`` is written.
    """
    k = C.shape[0]
    n = X.shape[0]
    U = np.zeros((k, 6, 6)) if want_jacobian else np.zeros((0, 6, 6))
    V = np.zeros((n, 3, 3)) if want_jacobian else np.zeros((0, 3, 3))
    gc = np.zeros((k, 6)) if want_jacobian else np.zeros((0, 6))
    gp = np.zeros((n, 3)) if want_jacobian else np.zeros((0, 3))
    behind = -1
    A = np.empty((2, 9))
    for o in range(o0, o1):
        i = oi[o]
        j = op[o]
        d0 = X[j, 0] - C[i, 0]
        d1 = X[j, 1] - C[i, 1]
        d2 = X[j, 2] - C[i, 2]
        q0 = R[i, 0, 0] * d0 + R[i, 1, 0] * d1 + R[i, 2, 0] * d2
        q1 = R[i, 0, 1] * d0 + R[i, 1, 1] * d1 + R[i, 2, 1] * d2
        q2 = R[i, 0, 2] * d0 + R[i, 1, 2] * d1 + R[i, 2, 2] * d2
        if q2 >= 0.0 and behind < 0:
            behind = o
        iq = 1.0 / q2
        a0 = q0 * iq
        a1 = q1 * iq
        fi = f[i]
        sx = 1.0 / sig[o, 0]
        sy = 1.0 / sig[o, 1]
        lres[o, 0] = (obs[o, 0] - (pp[i, 0] - fi * a0)) * sx
        lres[o, 1] = (obs[o, 1] - (pp[i, 1] - fi * a1)) * sy
        if not want_jacobian:
            continue
        s = -fi * iq
        # d(x, y)/dX (the point): row r of R^T is column r of R.
        for c in range(3):
            A[0, 6 + c] = s * (R[i, c, 0] - a0 * R[i, c, 2]) * sx
            A[1, 6 + c] = s * (R[i, c, 1] - a1 * R[i, c, 2]) * sy
            A[0, c] = -A[0, 6 + c]
            A[1, c] = -A[1, 6 + c]
        # d(x, y)/d(omega, phi, kappa): dq/da = dR_a^T (X - C).
        for a in range(3):
            e0 = dR[i, a, 0, 0] * d0 + dR[i, a, 1, 0] * d1 + dR[i, a, 2, 0] * d2
            e1 = dR[i, a, 0, 1] * d0 + dR[i, a, 1, 1] * d1 + dR[i, a, 2, 1] * d2
            e2 = dR[i, a, 0, 2] * d0 + dR[i, a, 1, 2] * d1 + dR[i, a, 2, 2] * d2
            A[0, 3 + a] = s * (e0 - a0 * e2) * sx
            A[1, 3 + a] = s * (e1 - a1 * e2) * sy
        w = wt[o]
        l0 = lres[o, 0]
        l1 = lres[o, 1]
        for r in range(6):
            gc[i, r] += w * (A[0, r] * l0 + A[1, r] * l1)
            for c in range(r, 6):
                U[i, r, c] += w * (A[0, r] * A[0, c] + A[1, r] * A[1, c])
            for c in range(3):
                W[o, r, c] = w * (A[0, r] * A[0, 6 + c] + A[1, r] * A[1, 6 + c])
        for r in range(3):
            gp[j, r] += w * (A[0, 6 + r] * l0 + A[1, 6 + r] * l1)
            for c in range(r, 3):
                V[j, r, c] += w * (A[0, 6 + r] * A[0, 6 + c] + A[1, 6 + r] * A[1, 6 + c])
    if want_jacobian:
        for i in range(k):
            for r in range(6):
                for c in range(r):
                    U[i, r, c] = U[i, c, r]
        for j in range(n):
            for r in range(3):
                for c in range(r):
                    V[j, r, c] = V[j, c, r]
    return U, V, gc, gp, behind


@njit(cache=True, nogil=True)
def invert_sym3(V: FloatArray) -> tuple[FloatArray, int]:
    """Inverses of symmetric positive definite 3 x 3 blocks; the index of a singular one or -1."""
    n = V.shape[0]
    out = np.empty((n, 3, 3))
    for j in range(n):
        a00, a01, a02 = V[j, 0, 0], V[j, 0, 1], V[j, 0, 2]
        a11, a12, a22 = V[j, 1, 1], V[j, 1, 2], V[j, 2, 2]
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        det = a00 * c00 + a01 * c01 + a02 * c02
        tr = (a00 + a11 + a22) / 3.0
        if not det > 1e-14 * tr * tr * tr:
            return out, j
        inv = 1.0 / det
        out[j, 0, 0] = c00 * inv
        out[j, 0, 1] = c01 * inv
        out[j, 0, 2] = c02 * inv
        out[j, 1, 0] = c01 * inv
        out[j, 1, 1] = c11 * inv
        out[j, 1, 2] = c12 * inv
        out[j, 2, 0] = c02 * inv
        out[j, 2, 1] = c12 * inv
        out[j, 2, 2] = c22 * inv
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
def back_substitute(
    W: FloatArray,
    Vinv: FloatArray,
    gp: FloatArray,
    dc: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
) -> FloatArray:
    """Point updates ``dp_j = V_j^-1 (gp_j - sum_a W_a^T dc_(i_a))``."""
    n = ptr.shape[0] - 1
    dp = np.empty((n, 3))
    t = np.empty(3)
    for j in range(n):
        for c in range(3):
            t[c] = gp[j, c]
        for a in range(ptr[j], ptr[j + 1]):
            i = oi[a]
            for c in range(3):
                s = 0.0
                for r in range(6):
                    s += W[a, r, c] * dc[i, r]
                t[c] -= s
        for c in range(3):
            dp[j, c] = Vinv[j, c, 0] * t[0] + Vinv[j, c, 1] * t[1] + Vinv[j, c, 2] * t[2]
    return dp


@njit(cache=True, nogil=True)
def point_covariances(
    W: FloatArray,
    Vinv: FloatArray,
    Qcc: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
) -> FloatArray:
    """``Q_pp,j = V_j^-1 + V_j^-1 (sum_(a, b) W_a^T Qcc_(i_a i_b) W_b) V_j^-1``.

    ``Qcc`` is the dense inverse of the reduced camera system (6k x 6k); Triggs et al. 2000,
    sec. 6.1, the covariance of the eliminated parameters.
    """
    n = ptr.shape[0] - 1
    Q = np.empty((n, 3, 3))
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
                        for x in range(6):
                            wa = W[a, x, r]
                            if wa == 0.0:
                                continue
                            row = 6 * ia + x
                            for y in range(6):
                                s += wa * Qcc[row, 6 * ib + y] * W[bb, y, c]
                        M[r, c] += s
        Q[j] = Vinv[j] + Vinv[j] @ M @ Vinv[j]
    return Q
