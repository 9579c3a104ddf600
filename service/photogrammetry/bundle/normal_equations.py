"""The normal equations of the bundle adjustment, reduced to the camera system, and their
solution.

Each step eliminates the points by the Schur complement so that it solves only the reduced
camera system (Triggs et al., "Bundle adjustment - a modern synthesis", 2000, sec. 6.1),
with the Marquardt damping on the diagonal and, with self-calibration, bordered by the
calibration parameters (kept in the reduced system). The reduced system is solved by a
dense Cholesky factorisation for small blocks (and with inner constraints), by a banded
Cholesky after a reverse Cuthill-McKee ordering, by a sparse LU (SuperLU, minimum-degree
ordering on ``A^T + A``, symmetric mode: the damped system is positive definite) or by
conjugate gradients with a block-Jacobi preconditioner. :meth:`NormalEquations.counts`
gives the observation equations, unknowns and datum defect (the redundancy).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
from numpy.typing import NDArray

from .._validate import FloatArray
from ..errors import DegenerateConfiguration, NoConvergence
from . import _kernels
from .linearize import Data, Linear, Structure, map_chunks

__all__ = ["DENSE_LIMIT_IMAGES", "NormalEquations"]

IntArray = NDArray[np.int64]

#: Above this many images the reduced camera system is solved by sparse LU, below it dense.
DENSE_LIMIT_IMAGES = 50

_SINGULAR = (
    "reduced camera system is singular: the datum is not fixed or a part of the block is not "
    "connected"
)


class NormalEquations:
    """The normal equations of a block of ``k`` images on the structure ``s``, reduced to the
    camera system (points eliminated), bordered by the calibration parameters ``cal_mask``
    estimates, with the exterior orientation elements ``fixed`` held, and their solution by
    ``linear_solver`` (:attr:`.solver.AdjustmentOptions.linear_solver`; ``pcg_tolerance``,
    ``pcg_max_iterations`` for conjugate gradients). ``inner``: a free network, whose datum
    comes from inner constraints (:func:`.datum.nullspace`)."""

    def __init__(
        self,
        s: Structure,
        d: Data,
        fixed: IntArray,
        inner: bool,
        k: int,
        cal_mask: NDArray[np.bool_],
        *,
        linear_solver: str,
        pcg_tolerance: float,
        pcg_max_iterations: int,
    ) -> None:
        self.s = s
        self.d = d
        self.cal_mask = cal_mask  # (c, 8) parameters estimated
        self.border_off: tuple[IntArray, FloatArray, FloatArray] | None = None
        self.calib = bool(cal_mask.any())
        self.n_cam = int(cal_mask.shape[0])
        self.linear_solver = linear_solver
        self.pcg_tolerance = pcg_tolerance
        self.pcg_max_iterations = pcg_max_iterations
        self.fixed = fixed
        self.inner = inner
        self.k = k
        fixed_mask = np.zeros(6 * k, dtype=bool)
        fixed_mask[fixed] = True
        rows = s.csc_indices
        cols = np.repeat(np.arange(6 * k), np.diff(s.csc_indptr))
        self.fixed_entries = np.flatnonzero(fixed_mask[rows] | fixed_mask[cols])
        self.fixed_diag = s.csc_diag[fixed_mask[rows[s.csc_diag]]]
        self.fixed_mask = fixed_mask
        self.chosen: str = "choose"
        self.cal_scale = np.ones((self.n_cam, 8))

    def reduced(
        self, lin: Linear, lam: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, tuple[FloatArray, FloatArray, FloatArray]]:
        """Damped ``V^-1``, the reduced system's CSC data, its right-hand side and, with
        self-calibration, the bordering blocks ``(S_eq (6k, 8c), S_qq (8c, 8c), b_q (8c,))``
        (Triggs et al. 2000, sec. 6.1, with the camera parameters kept in the reduced system).
        """
        U = lin.U.copy()
        V = lin.V.copy()
        if lam > 0:
            iu = np.arange(6)
            iv = np.arange(3)
            U[:, iu, iu] += lam * np.clip(U[:, iu, iu], 1e-6, 1e32)
            V[:, iv, iv] += lam * np.clip(V[:, iv, iv], 1e-6, 1e32)
        Vinv, bad = _kernels.invert_sym3(V)
        if bad >= 0:
            raise DegenerateConfiguration(f"point {bad}: not determined (rays parallel or too few)")

        def part(j0: int, j1: int, _o0: int, _o1: int, c0: int) -> tuple[FloatArray, FloatArray]:
            out: tuple[FloatArray, FloatArray] = _kernels.schur(
                U,
                lin.W,
                Vinv,
                lin.gc,
                lin.gp,
                self.s.ptr,
                self.s.oi,
                self.s.pair_block,
                self.s.diag_block,
                self.s.n_blocks,
                j0,
                j1,
                c0,
                j0 == 0,
            )
            return out

        parts = map_chunks(part, self.s.chunks)
        S = parts[0][0] + sum(p[0] for p in parts[1:])
        b = parts[0][1] + sum(p[1] for p in parts[1:])
        data = S.reshape(-1)[self.s.csc_src]
        data[self.fixed_entries] = 0.0
        data[self.fixed_diag] = 1.0
        rhs = b.reshape(-1).copy()
        rhs[self.fixed_mask] = 0.0
        border = self._border(lin, Vinv, lam) if self.calib else (np.zeros((0,)),) * 3
        return Vinv, data, rhs, border

    def _border(
        self, lin: Linear, Vinv: FloatArray, lam: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        k, c = self.k, self.n_cam
        cam = self.d.cam

        def part(j0: int, j1: int, _o0: int, _o1: int, _c0: int) -> tuple[FloatArray, ...]:
            out: tuple[FloatArray, ...] = _kernels.schur_calib(
                lin.W, lin.Wq, Vinv, lin.gp, self.s.ptr, self.s.oi, cam, c, j0, j1
            )
            return out

        parts = map_chunks(part, self.s.chunks)
        Seq4: FloatArray = -np.sum([p[0] for p in parts], axis=0)  # (k, c, 6, 8)
        Sqq4: FloatArray = -np.sum([p[1] for p in parts], axis=0)  # (c, c, 8, 8)
        bq: FloatArray = -np.sum([p[2] for p in parts], axis=0)  # (c, 8)
        Seq4[np.arange(k), cam] += lin.Uq
        np.add.at(Sqq4, (cam, cam), lin.Uqq)
        np.add.at(bq, cam, lin.gq)
        Seq = Seq4.transpose(0, 2, 1, 3).reshape(6 * k, 8 * c)
        Sqq = Sqq4.transpose(0, 2, 1, 3).reshape(8 * c, 8 * c)
        bq = bq.reshape(-1)
        # Weighted priors on the calibration parameters (observations q = prior, sigma).
        wq = self.d.cal_w.reshape(-1)
        Sqq[np.diag_indices_from(Sqq)] += wq**2
        bq += wq * lin.lq.reshape(-1)
        # The calibration parameters are damped on the diagonal of their reduced block (points
        # eliminated): :meth:`.solver._Solver.run` predicts the decrease with the same scale.
        self.cal_scale = np.clip(np.diagonal(Sqq).copy(), 1e-6, 1e32).reshape(c, 8)
        if lam > 0:
            Sqq[np.diag_indices_from(Sqq)] += lam * self.cal_scale.reshape(-1)
        off = ~self.cal_mask.reshape(-1)
        # The border of the parameters held out of the system, kept for the covariance of
        # held parameters with a prior (:func:`.statistics.consider_covariance`).
        self.border_off = (np.flatnonzero(off), Seq[:, off].copy(), Sqq[:, off].copy())
        Seq[:, off] = 0.0
        Seq[self.fixed_mask, :] = 0.0
        Sqq[off, :] = 0.0
        Sqq[:, off] = 0.0
        Sqq[off, off] = 1.0
        bq[off] = 0.0
        return Seq, Sqq, bq

    def _band_layout(self) -> None:
        """Block-level reverse Cuthill-McKee ordering and the banded layout of its lower part.

        Strip-wise blocks have a narrow band after RCM (Cuthill & McKee 1969, reversed as in
        George & Liu, "Computer solution of large sparse positive definite systems", 1981);
        LAPACK's banded Cholesky (dpbtrf) then beats a general sparse LU.
        """
        s, k = self.s, self.k
        B = scipy.sparse.coo_matrix(
            (np.ones(len(s.block_i)), (s.block_i, s.block_k)), shape=(k, k)
        ).tocsr()
        B = (B + B.T).tocsr()
        order = scipy.sparse.csgraph.reverse_cuthill_mckee(B, symmetric_mode=True)
        P = (6 * order[:, None] + np.arange(6)[None, :]).ravel()
        inv = np.empty_like(P)
        inv[P] = np.arange(P.size)
        rows = inv[s.csc_indices]
        cols = inv[np.repeat(np.arange(6 * k), np.diff(s.csc_indptr))]
        lower = np.flatnonzero(rows >= cols)
        bw = int((rows[lower] - cols[lower]).max())
        self.band_perm = P
        self.band_width = bw
        self.band_src = lower
        self.band_pos = (rows[lower] - cols[lower]) * (6 * k) + cols[lower]

    def _solve_banded(self, data: FloatArray, rhs: FloatArray) -> FloatArray:
        n = 6 * self.k
        ab = np.zeros((self.band_width + 1) * n)
        ab[self.band_pos] = data[self.band_src]
        try:
            c = scipy.linalg.cholesky_banded(
                ab.reshape(self.band_width + 1, n), lower=True, check_finite=False
            )
        except np.linalg.LinAlgError as exc:
            raise DegenerateConfiguration(_SINGULAR) from exc
        y: FloatArray = scipy.linalg.cho_solve_banded(
            (c, True), rhs[self.band_perm], check_finite=False
        )
        x = np.empty_like(y)
        x[self.band_perm] = y
        return x

    def _solve_lu(self, data: FloatArray, rhs: FloatArray) -> FloatArray:
        n = 6 * self.k
        S = scipy.sparse.csc_matrix((data, self.s.csc_indices, self.s.csc_indptr), shape=(n, n))
        try:
            lu = scipy.sparse.linalg.splu(
                S,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as exc:
            raise DegenerateConfiguration(_SINGULAR) from exc
        x: FloatArray = lu.solve(rhs)
        return x

    def _solve_pcg(self, data: FloatArray, rhs: FloatArray) -> FloatArray:
        """Conjugate gradients preconditioned by the inverse 6 x 6 diagonal blocks."""
        n = 6 * self.k
        S = scipy.sparse.csr_matrix(
            scipy.sparse.csc_matrix((data, self.s.csc_indices, self.s.csc_indptr), shape=(n, n))
        )
        diag = np.stack([S[6 * i : 6 * i + 6, 6 * i : 6 * i + 6].toarray() for i in range(self.k)])
        Dinv = np.linalg.inv(diag)
        M = scipy.sparse.linalg.LinearOperator(
            (n, n),
            matvec=lambda v: np.einsum("kij,kj->ki", Dinv, v.reshape(self.k, 6)).ravel(),
            dtype=np.float64,
        )
        x, info = scipy.sparse.linalg.cg(
            S, rhs, M=M, rtol=self.pcg_tolerance, maxiter=self.pcg_max_iterations
        )
        if info != 0:
            raise NoConvergence(
                f"conjugate gradients: no convergence in {self.pcg_max_iterations} "
                "iterations on the reduced camera system"
            )
        out: FloatArray = x
        return out

    def solve(self, data: FloatArray, rhs: FloatArray, G: FloatArray | None) -> FloatArray:
        """Solve the (damped) reduced camera system (``rhs`` a vector or a matrix of columns),
        by the method chosen for this block."""
        method: str = self.linear_solver
        if method == "auto":
            method = "dense" if self.k <= DENSE_LIMIT_IMAGES or G is not None else self.chosen
        if method == "dense" or G is not None:
            n = 6 * self.k
            S = scipy.sparse.csc_matrix((data, self.s.csc_indices, self.s.csc_indptr), shape=(n, n))
            M = S.toarray()
            if G is not None:
                M += G @ G.T
            try:
                cf = scipy.linalg.cho_factor(M, lower=True, check_finite=False)
            except np.linalg.LinAlgError as exc:
                raise DegenerateConfiguration(_SINGULAR) from exc
            x: FloatArray = scipy.linalg.cho_solve(cf, rhs, check_finite=False)
            return x
        if method == "pcg":
            if rhs.ndim == 2:
                return np.column_stack([self._solve_pcg(data, r) for r in rhs.T])
            return self._solve_pcg(data, rhs)
        if method == "banded":
            if not hasattr(self, "band_perm"):
                self._band_layout()
            return self._solve_banded(data, rhs)
        if method == "sparse_lu":
            return self._solve_lu(data, rhs)
        # "choose": banded Cholesky when the RCM band is narrow (strip-wise blocks: its cost
        # n bw^2 is then below SuperLU's on this machine), else sparse LU.
        self._band_layout()
        n = 6 * self.k
        self.chosen = "banded" if self.band_width <= max(60, n // 6) else "sparse_lu"
        return self.solve(data, rhs, G)

    def counts(self) -> tuple[int, int, int]:
        """Observation equations, unknowns and the datum defect of this system: image
        measurements (2 each), given control components, GNSS and IMU (3 each), priors of
        estimated calibration parameters; exterior orientations less the fixed elements,
        points that are measured, estimated calibration parameters; 7 with inner
        constraints."""
        d, s = self.d, self.s
        n_eq = 2 * len(s.order) + int(np.isfinite(d.ctrl_sig).sum())
        n_eq += 3 * len(d.gnss_idx) + 3 * len(d.imu_idx) + int(np.count_nonzero(d.cal_w))
        n_unk = 6 * self.k - len(self.fixed) + 3 * len(np.unique(s.op))
        n_unk += int(self.cal_mask.sum())
        return n_eq, n_unk, 7 if self.inner else 0

    def redundancy(self) -> int:
        """Observation equations minus unknowns plus the datum defect (:meth:`counts`)."""
        n_eq, n_unk, defect = self.counts()
        return n_eq - n_unk + defect
