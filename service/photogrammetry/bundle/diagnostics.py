"""Why an adjustment did not converge: which parameters or images are to blame.

A run that diverges, crawls or reaches the iteration limit (:meth:`.solver._Solver.run`)
raises a :class:`BundleNoConvergence` whose :class:`ConvergenceDiagnosis` names the largest
updates of its last step and the drift over its last accepted steps (each normalised by the
square root of the undamped normal matrix diagonal: in units of the parameter's conditional
standard deviation), and the condition number and weakest directions (eigenvectors of the
smallest eigenvalues) of the Jacobi-scaled reduced system, described in named parameters.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from .._validate import FloatArray
from ..errors import NoConvergence
from .datum import nullspace
from .linearize import Linear, State, wrap_angles
from .normal_equations import NormalEquations
from .problem import (
    CALIBRATION_PARAMETERS,
    CALIBRATION_UNITS,
    EXTERIOR_ELEMENTS,
    EXTERIOR_UNITS,
    BundleProblem,
)

__all__ = [
    "DENSE_EIGEN_LIMIT",
    "BundleNoConvergence",
    "ConvergenceDiagnosis",
    "ParameterUpdate",
    "describe_direction",
    "no_convergence",
    "parameter_names",
]

#: Unknowns of the reduced system up to which a failed run's weakest directions come from a
#: dense eigen decomposition (above: shift-invert Lanczos on the sparse system).
DENSE_EIGEN_LIMIT = 3000


@dataclass(frozen=True)
class ParameterUpdate:
    """One unknown's update: ``normalized`` is ``|update| sqrt(N_ii)``, the update in units of
    the parameter's conditional standard deviation (the whitened cost change it alone makes)."""

    parameter: str
    update: float
    unit: str
    normalized: float


@dataclass(frozen=True)
class ConvergenceDiagnosis:
    """Why an adjustment did not converge (see :class:`BundleNoConvergence`).

    Attributes
    ----------
    reason
        Diverging, crawling or the iteration limit (:meth:`.solver._Solver.run`).
    iterations, cost
        Iterations of the failed run and its last accepted cost.
    largest_updates
        The largest updates of the last trial step (images' exterior orientation elements,
        calibration parameters and the largest point update).
    largest_changes
        The largest changes over the last (up to ten) accepted steps: the drift.
    condition
        Condition number of the undamped reduced system (bordered by the calibration
        parameters) after Jacobi scaling; None where it could not be computed (a large free
        network).
    weakest_directions
        Its eigenvectors of the smallest eigenvalues, each described by the named parameters
        that carry most of it (share of the squared vector).
    """

    reason: str
    iterations: int
    cost: float
    largest_updates: tuple[ParameterUpdate, ...]
    largest_changes: tuple[ParameterUpdate, ...]
    condition: float | None
    weakest_directions: tuple[str, ...]


class BundleNoConvergence(NoConvergence):
    """The bundle adjustment did not converge; :attr:`diagnosis` says which parameters or
    images are to blame (a :class:`NoConvergence`, so callers that catch that still do)."""

    def __init__(self, message: str, diagnosis: ConvergenceDiagnosis) -> None:
        super().__init__(message)
        self.diagnosis = diagnosis


def parameter_names(problem: BundleProblem) -> list[str]:
    """Names of the bordered reduced system's unknowns: each image's exterior orientation
    elements, then each camera's calibration parameters."""
    names = [
        f"image '{problem.image_names[i]}' {EXTERIOR_ELEMENTS[e]}"
        for i in range(problem.n_images)
        for e in range(6)
    ]
    names += [
        f"camera '{problem.camera_names[c]}' {CALIBRATION_PARAMETERS[p]}"
        for c in range(problem.n_cameras)
        for p in range(8)
    ]
    return names


def describe_direction(v: FloatArray, problem: BundleProblem, names: list[str]) -> str:
    """The parameters carrying most of ``v`` (share of ``v^2``): exterior elements summed
    over images (one image named when it holds most of its element's share) from 5 %,
    calibration parameters from 1 % (one of them against the elements of many images)."""
    k = problem.n_images
    e2 = v**2 / max(float(np.sum(v**2)), 1e-300)
    parts: list[tuple[float, str]] = []
    eo = e2[: 6 * k].reshape(k, 6)
    for e in range(6):
        tot = float(eo[:, e].sum())
        if tot < 0.05:
            continue
        i = int(np.argmax(eo[:, e]))
        if eo[i, e] > 0.5 * tot:
            parts.append((tot, f"image '{problem.image_names[i]}' {EXTERIOR_ELEMENTS[e]}"))
        else:
            cnt = int(np.sum(np.cumsum(np.sort(eo[:, e])[::-1]) < 0.9 * tot)) + 1
            parts.append((tot, f"{EXTERIOR_ELEMENTS[e]} of {cnt} images"))
    for j in np.flatnonzero(e2[6 * k :] >= 0.01):
        parts.append((float(e2[6 * k + j]), names[6 * k + j]))
    parts.sort(key=lambda x: -x[0])
    return ", ".join(f"{name} {100 * w:.2g} %" for w, name in parts[:5])


def no_convergence(
    problem: BundleProblem,
    eq: NormalEquations,
    st: State,
    lin: Linear,
    its: int,
    failure: str | None,
    last_step: tuple[FloatArray, FloatArray, FloatArray] | None,
    recent: Sequence[tuple[FloatArray, FloatArray, FloatArray]],
) -> BundleNoConvergence:
    """The error of a failed run with its :class:`ConvergenceDiagnosis`.

    The run (:meth:`.eq._Solver.run`) ended at ``st`` with the linearisation ``lin``
    after ``its`` iterations on the normal equations ``eq``, for the reason ``failure``;
    ``last_step`` is its last trial step ``(d exterior (k, 6), d calibration (c, 8),
    d points (n, 3))`` and ``recent`` the exterior orientation, angles and calibration of
    its last accepted states, oldest first (the drift).

    Updates are normalised by the square root of the undamped normal matrix diagonal (the
    reduced camera system's for the exterior orientation, the bordering block's for the
    calibration, the point blocks' for points). The weakest directions are the eigenvectors
    of the two smallest eigenvalues of the Jacobi-scaled bordered reduced system
    ``D^-1/2 M D^-1/2`` (its condition number: largest over smallest eigenvalue), with the
    inner constraints added for a free network; computed densely up to
    ``DENSE_EIGEN_LIMIT`` unknowns, above it by shift-invert Lanczos on the sparse system
    (not for a free network, whose dense datum constraints would fill it).
    """
    k, c = problem.n_images, problem.n_cameras
    names = parameter_names(problem)
    _, data, _, (Seq, Sqq, _) = eq.reduced(lin, 0.0)
    diag = np.concatenate([data[eq.s.csc_diag], np.diag(Sqq) if eq.calib else np.ones(8 * c)])
    mask = np.concatenate([~eq.fixed_mask, eq.cal_mask.reshape(-1)])

    def top(x: FloatArray, how_many: int) -> tuple[ParameterUpdate, ...]:
        """The largest normalised entries: ``how_many`` exterior orientation elements, then
        the three largest calibration parameters (always named: they are the usual
        suspects)."""
        z = np.abs(x) * np.sqrt(np.clip(diag, 0.0, None)) * mask
        z_eo = z.copy()
        z_eo[6 * k :] = 0.0
        z_q = z.copy()
        z_q[: 6 * k] = 0.0
        units = list(EXTERIOR_UNITS) * k + list(CALIBRATION_UNITS) * c
        return tuple(
            ParameterUpdate(
                parameter=names[a], update=float(x[a]), unit=units[a], normalized=float(z[a])
            )
            for a in list(np.argsort(-z_eo)[:how_many]) + list(np.argsort(-z_q)[:3])
            if z[a] > 0
        )

    updates: tuple[ParameterUpdate, ...] = ()
    if last_step is not None:
        dc, dq, dp = last_step
        updates = top(np.concatenate([dc.reshape(-1), dq.reshape(-1)]), 5)
        vd = np.sqrt(np.clip(np.diagonal(lin.V, axis1=1, axis2=2), 0.0, None))
        zp = np.linalg.norm(dp * vd, axis=1)
        j = int(np.argmax(zp)) if zp.size else -1
        if j >= 0 and zp[j] > 0:
            updates += (
                ParameterUpdate(
                    parameter=f"point '{problem.point_names[j]}'",
                    update=float(np.linalg.norm(dp[j])),
                    unit="m",
                    normalized=float(zp[j]),
                ),
            )
    C0, ang0, cal0 = recent[0]
    change = np.concatenate(
        [
            np.column_stack([st.C - C0, wrap_angles(st.ang - ang0)]).reshape(-1),
            (st.cal - cal0).reshape(-1),
        ]
    )
    changes = top(change, 3)
    condition: float | None = None
    weakest: list[str] = []
    n_eo = 6 * k
    S = scipy.sparse.csc_matrix((data, eq.s.csc_indices, eq.s.csc_indptr), shape=(n_eo, n_eo))
    border = scipy.sparse.csc_matrix(Seq) if eq.calib else None
    corner = scipy.sparse.csc_matrix(Sqq if eq.calib else np.eye(8 * c))
    w = vecs = None
    if n_eo + 8 * c <= DENSE_EIGEN_LIMIT:
        M = S.toarray()
        if eq.inner:
            G = nullspace(st)[0]
            M += G @ G.T
        full = np.eye(n_eo + 8 * c)
        full[:n_eo, :n_eo] = M
        if eq.calib:
            full[:n_eo, n_eo:] = Seq
            full[n_eo:, :n_eo] = Seq.T
            full[n_eo:, n_eo:] = Sqq
        dd = np.sqrt(np.clip(np.diag(full), 1e-300, None))
        w, vecs = np.linalg.eigh(full / np.outer(dd, dd))
        condition = float(w[-1] / max(w[0], 1e-300 * w[-1]))
    elif not eq.inner:
        # Large blocks: the two smallest eigenpairs by shift-invert Lanczos (ARPACK through
        # scipy's eigsh, sigma = 0: a sparse LU of the scaled system), the largest directly.
        full_sp = scipy.sparse.bmat([[S, border], [None if border is None else border.T, corner]])
        full_sp = scipy.sparse.csc_matrix(full_sp)
        dd = np.sqrt(np.clip(full_sp.diagonal(), 1e-300, None))
        Dm = scipy.sparse.diags(1.0 / dd)
        scaled = scipy.sparse.csc_matrix(Dm @ full_sp @ Dm)
        try:
            w, vecs = scipy.sparse.linalg.eigsh(scaled, k=2, sigma=0.0, which="LM")
            largest = np.asarray(
                scipy.sparse.linalg.eigsh(scaled, k=1, which="LA", return_eigenvectors=False)
            )
            lam_max = float(largest.reshape(-1)[0])
            order = np.argsort(w)
            w, vecs = w[order], vecs[:, order]
            condition = lam_max / max(float(w[0]), 1e-300 * lam_max)
        except (RuntimeError, scipy.sparse.linalg.ArpackError):
            w = vecs = None
    if w is not None and vecs is not None:
        for a in range(min(2, len(w))):
            weakest.append(
                f"eigenvalue {w[a]:.2e}: " + describe_direction(vecs[:, a], problem, names)
            )
    reason = failure or "no convergence"
    diagnosis = ConvergenceDiagnosis(
        reason=reason,
        iterations=its,
        cost=float(lin.cost),
        largest_updates=updates,
        largest_changes=changes,
        condition=condition,
        weakest_directions=tuple(weakest),
    )

    def fmt(u: ParameterUpdate) -> str:
        return f"{u.parameter} {u.update:+.3g} {u.unit} ({u.normalized:.3g} sigma)"

    msg = f"bundle adjustment: no convergence: {reason} (cost {lin.cost:.6g})"
    if updates:
        msg += "; largest updates of the last step: " + ", ".join(fmt(u) for u in updates)
    if changes:
        msg += f"; largest changes over the last {len(recent) - 1} steps: " + ", ".join(
            fmt(u) for u in changes
        )
    if condition is not None:
        msg += f"; reduced system condition {condition:.2e}, weakest directions: " + "; ".join(
            weakest
        )
    return BundleNoConvergence(msg, diagnosis)
