"""Compiled (numba) inner loops of the library (private module).

Each kernel is one pass over the observations that accumulates per-point sums, with the
algebra documented at its public caller. Kernels never raise: they return a status code and
the index at fault, and the caller raises the library's error naming it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._validate import FloatArray

OK = 0
FEW_IMAGES = 1
SINGULAR = 2
BEHIND = 3
NO_CONVERGENCE = 4


@njit(cache=True, nogil=True)
def _solve_sym3(
    A: FloatArray, b0: float, b1: float, b2: float, out: FloatArray, rel_det: float = 1e-13
) -> bool:
    """Solve the symmetric 3 x 3 system ``A`` (upper triangle a00 a01 a02 a11 a12 a22) by the
    adjugate; write the solution to ``out[0:3]`` and the inverse's upper triangle to
    ``out[3:9]``. False when ``det < rel_det (trace / 3)^3`` (for the default, rays within
    about 1e-6 rad of parallel).
    """
    a00, a01, a02, a11, a12, a22 = A[0], A[1], A[2], A[3], A[4], A[5]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    tr = (a00 + a11 + a22) / 3.0
    if not det > rel_det * tr * tr * tr:
        return False
    inv = 1.0 / det
    out[0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv
    out[1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv
    out[2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    out[3] = c00 * inv
    out[4] = c01 * inv
    out[5] = c02 * inv
    out[6] = c11 * inv
    out[7] = c12 * inv
    out[8] = c22 * inv
    return True


@njit(cache=True, nogil=True)
def intersect_points(
    u: FloatArray,
    w: FloatArray,
    pidx: np.ndarray,
    iidx: np.ndarray,
    R: FloatArray,
    C: FloatArray,
    f: FloatArray,
    wx: FloatArray,
    wy: FloatArray,
    n: int,
    max_iterations: int,
    tolerance: float,
) -> tuple[int, int, int, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Forward intersection of ``n`` points (see :func:`..intersection.intersect`).

    ``u, w`` are the image coordinates reduced to the principal point; ``R (k, 3, 3)``,
    ``C (k, 3)``, ``f (k,)`` per image. Returns ``(status, index, iterations, X (n, 3),
    v (m, 2), Q (n, 3, 3), vpv (n,))``.
    """
    m = u.shape[0]
    X = np.zeros((n, 3))
    v = np.zeros((m, 2))
    Q = np.zeros((n, 3, 3))
    vpv = np.zeros(n)
    # Two different images per point.
    first = np.full(n, -1)
    distinct = np.zeros(n, dtype=np.bool_)
    for o in range(m):
        p = pidx[o]
        if first[p] < 0:
            first[p] = iidx[o]
        elif first[p] != iidx[o]:
            distinct[p] = True
    for p in range(n):
        if not distinct[p]:
            return FEW_IMAGES, p, 0, X, v, Q, vpv
    # Linear start: sum_i (I - d d^T)(X - C_i) = 0.
    A = np.zeros((n, 6))
    b = np.zeros((n, 3))
    for o in range(m):
        p, k = pidx[o], iidx[o]
        d0 = R[k, 0, 0] * u[o] + R[k, 0, 1] * w[o] - R[k, 0, 2] * f[k]
        d1 = R[k, 1, 0] * u[o] + R[k, 1, 1] * w[o] - R[k, 1, 2] * f[k]
        d2 = R[k, 2, 0] * u[o] + R[k, 2, 1] * w[o] - R[k, 2, 2] * f[k]
        s = 1.0 / (d0 * d0 + d1 * d1 + d2 * d2)
        p00, p01, p02 = 1.0 - d0 * d0 * s, -d0 * d1 * s, -d0 * d2 * s
        p11, p12, p22 = 1.0 - d1 * d1 * s, -d1 * d2 * s, 1.0 - d2 * d2 * s
        A[p, 0] += p00
        A[p, 1] += p01
        A[p, 2] += p02
        A[p, 3] += p11
        A[p, 4] += p12
        A[p, 5] += p22
        c0, c1, c2 = C[k, 0], C[k, 1], C[k, 2]
        b[p, 0] += p00 * c0 + p01 * c1 + p02 * c2
        b[p, 1] += p01 * c0 + p11 * c1 + p12 * c2
        b[p, 2] += p02 * c0 + p12 * c1 + p22 * c2
    sol = np.empty(9)
    for p in range(n):
        if not _solve_sym3(A[p], b[p, 0], b[p, 1], b[p, 2], sol):
            return SINGULAR, p, 0, X, v, Q, vpv
        X[p, 0], X[p, 1], X[p, 2] = sol[0], sol[1], sol[2]
    # Gauss-Newton on the collinearity equations; the last pass only evaluates.
    iterations = 0
    converged = False
    for it in range(max_iterations + 1):
        A[:] = 0.0
        b[:] = 0.0
        vpv[:] = 0.0
        for o in range(m):
            p, k = pidx[o], iidx[o]
            dx0 = X[p, 0] - C[k, 0]
            dx1 = X[p, 1] - C[k, 1]
            dx2 = X[p, 2] - C[k, 2]
            q0 = R[k, 0, 0] * dx0 + R[k, 1, 0] * dx1 + R[k, 2, 0] * dx2
            q1 = R[k, 0, 1] * dx0 + R[k, 1, 1] * dx1 + R[k, 2, 1] * dx2
            q2 = R[k, 0, 2] * dx0 + R[k, 1, 2] * dx1 + R[k, 2, 2] * dx2
            if converged and q2 >= 0.0:
                return BEHIND, o, iterations, X, v, Q, vpv
            iq = 1.0 / q2
            a0, a1 = q0 * iq, q1 * iq
            vx = u[o] + f[k] * a0
            vy = w[o] + f[k] * a1
            v[o, 0], v[o, 1] = vx, vy
            s = -f[k] * iq
            jx0 = s * (R[k, 0, 0] - a0 * R[k, 0, 2])
            jx1 = s * (R[k, 1, 0] - a0 * R[k, 1, 2])
            jx2 = s * (R[k, 2, 0] - a0 * R[k, 2, 2])
            jy0 = s * (R[k, 0, 1] - a1 * R[k, 0, 2])
            jy1 = s * (R[k, 1, 1] - a1 * R[k, 1, 2])
            jy2 = s * (R[k, 2, 1] - a1 * R[k, 2, 2])
            ax, ay = wx[o], wy[o]
            A[p, 0] += ax * jx0 * jx0 + ay * jy0 * jy0
            A[p, 1] += ax * jx0 * jx1 + ay * jy0 * jy1
            A[p, 2] += ax * jx0 * jx2 + ay * jy0 * jy2
            A[p, 3] += ax * jx1 * jx1 + ay * jy1 * jy1
            A[p, 4] += ax * jx1 * jx2 + ay * jy1 * jy2
            A[p, 5] += ax * jx2 * jx2 + ay * jy2 * jy2
            b[p, 0] += ax * jx0 * vx + ay * jy0 * vy
            b[p, 1] += ax * jx1 * vx + ay * jy1 * vy
            b[p, 2] += ax * jx2 * vx + ay * jy2 * vy
            vpv[p] += ax * vx * vx + ay * vy * vy
        if converged:
            for p in range(n):
                if not _solve_sym3(A[p], 0.0, 0.0, 0.0, sol):
                    return SINGULAR, p, iterations, X, v, Q, vpv
                Q[p, 0, 0], Q[p, 0, 1], Q[p, 0, 2] = sol[3], sol[4], sol[5]
                Q[p, 1, 0], Q[p, 1, 1], Q[p, 1, 2] = sol[4], sol[6], sol[7]
                Q[p, 2, 0], Q[p, 2, 1], Q[p, 2, 2] = sol[5], sol[7], sol[8]
            return OK, -1, iterations, X, v, Q, vpv
        if it == max_iterations:
            break
        iterations = it + 1
        step = 0.0
        for p in range(n):
            if not _solve_sym3(A[p], b[p, 0], b[p, 1], b[p, 2], sol):
                return SINGULAR, p, iterations, X, v, Q, vpv
            for j in range(3):
                X[p, j] += sol[j]
                step = max(step, abs(sol[j]))
        if step < tolerance:
            converged = True
    return NO_CONVERGENCE, -1, iterations, X, v, Q, vpv
