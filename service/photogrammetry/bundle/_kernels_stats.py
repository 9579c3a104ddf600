"""Compiled pass for the adjustment's statistics (private module).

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
def observation_cofactors(
    A: FloatArray,
    W: FloatArray,
    Vinv: FloatArray,
    Qpp: FloatArray,
    Q: FloatArray,
    ptr: np.ndarray,
    oi: np.ndarray,
    ridx: np.ndarray,
    wt: FloatArray,
) -> FloatArray:
    """Diagonal of ``A_o Q_xx A_o^T`` (m, 2) for every observation (sorted by point).

    ``A (m, 2, R + 3)`` are the whitened design rows by the ``R`` reduced parameters of the
    observation's image (``ridx (k, R)`` into the dense reduced inverse ``Q``) and by the
    point; ``W (m, R, 3)`` the normal-matrix blocks built with the robust weights ``wt``; the
    cofactor of observation o's own weighted residual is then ``wt_o A_o Q_xx A_o^T``.
    """
    m = A.shape[0]
    R = ridx.shape[1]
    out = np.zeros((m, 2))
    n = ptr.shape[0] - 1
    Z = np.empty((R, 3))
    Qcp = np.empty((R, 3))
    for j in range(n):
        for a in range(ptr[j], ptr[j + 1]):
            ia = oi[a]
            # Z = sum_b Q[r_a, r_b] W_b
            Z[:, :] = 0.0
            for bb in range(ptr[j], ptr[j + 1]):
                ib = oi[bb]
                for r in range(R):
                    for c in range(3):
                        s = 0.0
                        for y in range(R):
                            s += Q[ridx[ia, r], ridx[ib, y]] * W[bb, y, c]
                        Z[r, c] += s
            for r in range(R):
                for c in range(3):
                    Qcp[r, c] = -(
                        Z[r, 0] * Vinv[j, 0, c] + Z[r, 1] * Vinv[j, 1, c] + Z[r, 2] * Vinv[j, 2, c]
                    )
            for row in range(2):
                s = 0.0
                for x in range(R):
                    ax = A[a, row, x]
                    if ax == 0.0:
                        continue
                    for y in range(R):
                        s += ax * Q[ridx[ia, x], ridx[ia, y]] * A[a, row, y]
                    for y in range(3):
                        s += 2.0 * ax * Qcp[x, y] * A[a, row, R + y]
                for x in range(3):
                    for y in range(3):
                        s += A[a, row, R + x] * Qpp[j, x, y] * A[a, row, R + y]
                out[a, row] = s * wt[a]
    return out
