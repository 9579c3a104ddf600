"""Compiled passes for the adjustment's statistics (private module).

Redundancy numbers ``r_i = 1 - (A_i Q_xx A_i^T)_ii`` of whitened observations (Förstner 1987;
Niemeier, "Ausgleichungsrechnung", sec. 12.2) with ``Q_xx`` restricted to the image and the
point of each observation, from the dense inverse ``Qcc`` of the reduced camera system:
``Q_cp,(i, j) = -sum_b Qcc_(i, i_b) W_b V_j^-1`` (Triggs et al. 2000, sec. 6.1).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .._validate import FloatArray


@njit(cache=True, nogil=True)
def design_rows(
    sig: FloatArray,
    oi: np.ndarray,
    op: np.ndarray,
    C: FloatArray,
    R: FloatArray,
    dR: FloatArray,
    f: FloatArray,
    X: FloatArray,
) -> FloatArray:
    """Whitened design rows ``A_o`` (m, 2, 9): by X0, Y0, Z0, omega, phi, kappa, X, Y, Z."""
    m = oi.shape[0]
    A = np.zeros((m, 2, 9))
    for o in range(m):
        i = oi[o]
        j = op[o]
        d0 = X[j, 0] - C[i, 0]
        d1 = X[j, 1] - C[i, 1]
        d2 = X[j, 2] - C[i, 2]
        q0 = R[i, 0, 0] * d0 + R[i, 1, 0] * d1 + R[i, 2, 0] * d2
        q1 = R[i, 0, 1] * d0 + R[i, 1, 1] * d1 + R[i, 2, 1] * d2
        q2 = R[i, 0, 2] * d0 + R[i, 1, 2] * d1 + R[i, 2, 2] * d2
        iq = 1.0 / q2
        a0 = q0 * iq
        a1 = q1 * iq
        s = -f[i] * iq
        sx = 1.0 / sig[o, 0]
        sy = 1.0 / sig[o, 1]
        for c in range(3):
            A[o, 0, 6 + c] = s * (R[i, c, 0] - a0 * R[i, c, 2]) * sx
            A[o, 1, 6 + c] = s * (R[i, c, 1] - a1 * R[i, c, 2]) * sy
            A[o, 0, c] = -A[o, 0, 6 + c]
            A[o, 1, c] = -A[o, 1, 6 + c]
        for a in range(3):
            e0 = dR[i, a, 0, 0] * d0 + dR[i, a, 1, 0] * d1 + dR[i, a, 2, 0] * d2
            e1 = dR[i, a, 0, 1] * d0 + dR[i, a, 1, 1] * d1 + dR[i, a, 2, 1] * d2
            e2 = dR[i, a, 0, 2] * d0 + dR[i, a, 1, 2] * d1 + dR[i, a, 2, 2] * d2
            A[o, 0, 3 + a] = s * (e0 - a0 * e2) * sx
            A[o, 1, 3 + a] = s * (e1 - a1 * e2) * sy
    return A


@njit(cache=True, nogil=True)
def observation_cofactors(
    A: FloatArray,
    W: FloatArray,
    Vinv: FloatArray,
    Qpp: FloatArray,
    Qcc: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
    wt: FloatArray,
) -> FloatArray:
    """Diagonal of ``A_o Q_xx A_o^T`` (m, 2) for every observation (sorted by point).

    ``W`` holds the normal-matrix blocks built with the robust weights ``wt``; the cofactor of
    observation o's own weighted residual is then ``wt_o A_o Q_xx A_o^T``.
    """
    m = A.shape[0]
    out = np.zeros((m, 2))
    n = ptr.shape[0] - 1
    Z = np.empty((6, 3))
    Qcp = np.empty((6, 3))
    for j in range(n):
        for a in range(ptr[j], ptr[j + 1]):
            ia = oi[a]
            # Z = sum_b Qcc[ia, ib] W_b
            Z[:, :] = 0.0
            for bb in range(ptr[j], ptr[j + 1]):
                ib = oi[bb]
                for r in range(6):
                    for c in range(3):
                        s = 0.0
                        for y in range(6):
                            s += Qcc[6 * ia + r, 6 * ib + y] * W[bb, y, c]
                        Z[r, c] += s
            for r in range(6):
                for c in range(3):
                    Qcp[r, c] = -(
                        Z[r, 0] * Vinv[j, 0, c] + Z[r, 1] * Vinv[j, 1, c] + Z[r, 2] * Vinv[j, 2, c]
                    )
            for row in range(2):
                s = 0.0
                for x in range(6):
                    ax = A[a, row, x]
                    for y in range(6):
                        s += ax * Qcc[6 * ia + x, 6 * ia + y] * A[a, row, y]
                    for y in range(3):
                        s += 2.0 * ax * Qcp[x, y] * A[a, row, 6 + y]
                for x in range(3):
                    for y in range(3):
                        s += A[a, row, 6 + x] * Qpp[j, x, y] * A[a, row, 6 + y]
                out[a, row] = s * wt[a]
    return out
