"""Bundle block adjustment (blokové vyrovnání) on the collinearity equations.

Levenberg-Marquardt (Marquardt 1963; the damping update of Nielsen 1999, as in Madsen,
Nielsen & Tingleff, "Methods for non-linear least squares problems", 2004, sec. 3.2) on the
whitened collinearity equations (seed, "Rovnice kolinearity"; CONVENTIONS.md), with the
points eliminated by the Schur complement so that each step solves only the reduced camera
system (Triggs et al., "Bundle adjustment - a modern synthesis", 2000, sec. 6.1), by a dense
Cholesky factorisation for small blocks and a sparse LU (SuperLU, minimum-degree ordering on
``A^T + A``, symmetric mode: the damped system is positive definite) for large ones.

Observations: image coordinates (mm, ideal), control point coordinates (per point and
component sigmas; xyz, xy or z), GNSS projection centres and IMU attitudes. The datum comes
from control and/or GNSS, from parameters the caller holds fixed, or, when neither is given,
from inner constraints on the exterior orientation (a free network, said so in the result).

Blunders: robust IRLS weights (Huber, Cauchy) and data snooping (Baarda 1968; Pope 1976 with
the a posteriori sigma0) on normalised residuals ``w_i = v_i / (sigma0 sqrt(r_i))``, with the
redundancy numbers ``r_i`` from :mod:`._kernels_stats`; the largest is rejected and the block
adjusted again until none exceeds the critical value.

The statistics themselves (cofactor matrices and their propagation, redundancy numbers,
normalised residuals, the snooping's critical value and rejections, the calibration
correlations) are functions on plain arrays in :mod:`.statistics`; this module assembles
their inputs from the normal equations and names the results.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal, TypedDict, TypeVar

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
from numpy.typing import NDArray

from .._validate import FloatArray, readonly
from ..errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints
from ..intersection import intersect
from ..rotation import rotation_derivatives, rotation_matrix
from . import _kernels, _kernels_stats, statistics
from .problem import BundleProblem, PointRole

__all__ = [
    "AdjustmentOptions",
    "BundleNoConvergence",
    "BundleResult",
    "CalibrationCorrelation",
    "ConvergenceDiagnosis",
    "ParameterUpdate",
    "Rejection",
    "adjust",
]

IntArray = NDArray[np.int64]
_T = TypeVar("_T")

CalibrationGroup = Literal["focal", "principal_point", "radial", "decentring"]
#: Self-calibration parameters of a camera, in the order of the design rows.
CALIBRATION_PARAMETERS = ("f", "x0", "y0", "K1", "K2", "K3", "P1", "P2")
#: Units of the calibration parameters (K and P in mm at the normalising radius r0).
CALIBRATION_UNITS = ("mm", "mm", "mm", "mm@r0", "mm@r0", "mm@r0", "mm@r0", "mm@r0")
#: Exterior orientation elements of an image, in the order of the design rows.
EXTERIOR_ELEMENTS = ("X0", "Y0", "Z0", "omega", "phi", "kappa")
_EO_UNITS = ("m", "m", "m", "rad", "rad", "rad")
_GROUP_COLUMNS: dict[str, tuple[int, ...]] = {
    "focal": (0,),
    "principal_point": (1, 2),
    "radial": (3, 4, 5),
    "decentring": (6, 7),
}

#: Above this many images the reduced camera system is solved by sparse LU, below it dense.
DENSE_LIMIT_IMAGES = 50

#: Unknowns of the reduced system up to which a failed run's weakest directions come from a
#: dense eigen decomposition (above: shift-invert Lanczos on the sparse system).
DENSE_EIGEN_LIMIT = 3000
#: Early stop (see :meth:`_Solver.run`): trial steps rejected in a row that mean divergence.
DIVERGE_REJECTIONS = 6
#: Accepted steps before the rate of the cost decrease is judged.
CRAWL_MIN_ITERATIONS = 10
#: Relative cost decrease per step below which a slowly shrinking decrease means crawling on
#: a plateau (above it the cost still falls fast, as far from the solution).
CRAWL_PLATEAU = 1e-3
#: Accepted steps in a row that must each be judged crawling before the run stops (one rate
#: from a single irregular step, e.g. a short step after a rejected trial in a curved valley,
#: is not enough: such a run went on to converge at iteration 30 of 100).
CRAWL_CONFIRM = 3
#: A rate of the cost decrease above this means the steps speed up (the damping gives way
#: along a weak direction: rates 1.25-1.8 on blocks with planimetric control that then
#: converged), not a crawl.
CRAWL_GROWING = 1.2
#: A run judged crawling whose remaining cost decrease (the geometric series of the last
#: decrease at the measured rate) is below this squared times sigma0^2 is converged, not
#: failed: the parameters are then within this many of their standard deviations of the
#: minimum, in every direction (see :meth:`_Solver.run`).
CRAWL_STATISTICAL_TOLERANCE = 0.1

_SINGULAR = (
    "reduced camera system is singular: the datum is not fixed or a part of the block is not "
    "connected"
)


@dataclass(frozen=True)
class AdjustmentOptions:
    """Options of :func:`adjust`; the defaults work on an ordinary block.

    Attributes
    ----------
    max_iterations
        Levenberg-Marquardt iterations per adjustment (each blunder round restarts the count).
    function_tolerance, parameter_tolerance, gradient_tolerance
        Stop when the relative cost decrease, the relative step or the largest whitened
        gradient element falls below these (Ceres's criteria, tighter defaults).
    initial_damping
        Starting Marquardt damping ``lambda`` (relative to the normal matrix diagonal).
    robust, robust_threshold
        IRLS loss on image observations: ``"none"``, ``"huber"`` or ``"cauchy"``, with its
        threshold in units of the observation's sigma.
    blunder_detection, alpha, critical_value, max_rejections
        Data snooping: reject the largest normalised residual above ``critical_value`` (default:
        the two-sided normal quantile of ``alpha`` divided among all tests, Bonferroni, and never
        below 3.29), at most ``max_rejections`` observations in all.
    fixed_images, fixed_parameters
        Exterior orientation held fixed: whole images, or ``(image, element)`` pairs with
        element 0..5 = X0, Y0, Z0, omega, phi, kappa. Used to fix a gauge like Ceres's.
    compute_covariance
        Compute the covariance of every image and point (a dense inverse of the reduced
        camera system: about (6k)^2 * 8 bytes).
    self_calibration
        Interior orientation estimated per camera, by groups (off by default): ``"focal"``
        (f), ``"principal_point"`` (x0, y0), ``"radial"`` (K1, K2, K3) and ``"decentring"``
        (P1, P2) of the model in :func:`._kernels._design` (radii normalised by ``r0``, the
        largest image radius of the camera's observations). PITFALLS.md: a flat nadir block
        cannot separate f from the flying height; control hides it at the check points.
        Priors on the parameters: :attr:`.problem.BundleProblem.calibration_prior` and
        ``calibration_prior_sigma``.
    hold_undetermined, hold_correlation, hold_information
        With self-calibration, parameters the block cannot determine are held at their prior
        value (named in the warnings) and the block adjusted again without them (see
        :func:`adjust`, "Held calibration parameters"): those whose correlation with the
        common part of an exterior orientation element of the camera's images exceeds
        ``hold_correlation`` in absolute value, and those with a prior whose a-posteriori
        sigma (cofactor, before the sigma0 scaling) exceeds ``hold_information`` times the
        prior's sigma. The correlation rule applies only to parameters whose relative sigma
        (cofactor sigma over f for f, x0, y0; over r0 for the distortion) exceeds
        ``hold_sigma_fraction`` (0.2 %: PITFALLS.md's drift of f is 1-2 %; a flat 2 x 4 film
        block with 1.5 deg tilts gives 0.27 % at a correlation of 0.99995 with the flying
        height, and Levenberg-Marquardt creeps along it; 100 m of relief at 1500 m gives
        0.1 %, 300 m 0.02 %).
    early_stop
        Stop as soon as non-convergence is clear (diverging or crawling, see
        :meth:`_Solver.run`) instead of at ``max_iterations``.
    num_threads
        Threads that form the normal equations and the Schur complement (numba kernels
        without the GIL, each over its own range of points).
    linear_solver, pcg_tolerance, pcg_max_iterations
        How each step solves the reduced camera system: ``"dense"`` Cholesky, ``"banded"``
        Cholesky after a reverse Cuthill-McKee ordering, ``"sparse_lu"`` (SuperLU), or
        ``"pcg"`` (conjugate gradients with a block-Jacobi preconditioner, for very large
        blocks). ``"auto"``: dense up to 50 images, above that banded when the ordered
        band is at most a sixth of the system, else sparse LU.
    """

    max_iterations: int = 100
    function_tolerance: float = 1e-12
    parameter_tolerance: float = 1e-12
    gradient_tolerance: float = 1e-10
    initial_damping: float = 1e-4
    robust: Literal["none", "huber", "cauchy"] = "none"
    robust_threshold: float = 3.0
    blunder_detection: bool = True
    alpha: float = 0.001
    critical_value: float | None = None
    max_rejections: int = 1000
    fixed_images: tuple[int, ...] = ()
    fixed_parameters: tuple[tuple[int, int], ...] = ()
    compute_covariance: bool = True
    linear_solver: Literal["auto", "dense", "banded", "sparse_lu", "pcg"] = "auto"
    num_threads: int = 2
    self_calibration: tuple[CalibrationGroup, ...] = ()
    pcg_tolerance: float = 1e-12
    pcg_max_iterations: int = 2000
    hold_undetermined: bool = True
    hold_correlation: float = 0.95
    hold_information: float = 0.9
    hold_sigma_fraction: float = 0.002
    early_stop: bool = True


@dataclass(frozen=True)
class Rejection:
    """An observation removed by data snooping.

    ``kind`` is ``"image"`` (an image measurement of a point) or ``"control"`` (the given
    coordinates of a control point, which then stays in the block as a tie point).
    """

    kind: Literal["image", "control"]
    observation: int
    image: str | None
    point: str
    normalized_residual: float
    residual: tuple[float, ...]


@dataclass(frozen=True)
class CalibrationCorrelation:
    """A correlation of a self-calibration parameter with the exterior orientation.

    ``image`` None: with the common part of ``element`` over the camera's ``images`` images
    (their mean: the mean Z0 is the flying height of the focal length / flying height trap,
    the mean omega, phi, X0, Y0 those of the principal point / attitude trap); else with that
    one image's element. For a parameter held because the block adds little to its prior,
    ``element`` is ``"prior"``, ``images`` 0 and ``correlation`` the ratio of its
    a-posteriori to its prior sigma.
    """

    camera: str
    parameter: str
    element: str
    image: str | None
    images: int
    correlation: float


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
        Diverging, crawling or the iteration limit (:meth:`_Solver.run`).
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


@dataclass(frozen=True)
class BundleResult:
    """The adjusted block with its precision.

    Attributes
    ----------
    position, angles : (k, 3)
        Adjusted projection centres (m) and omega, phi, kappa (rad).
    points : (n, 3)
        Adjusted coordinates of tie and control points; check points: intersected from their
        measurements in the adjusted images (never adjusted), where ``check_intersected``.
    residuals_mm, residuals_px : (m, 2)
        Observed minus computed image coordinates of every observation (check points'
        against their intersected coordinates), in mm and in pixels of its image.
    used : (m,) bool
        Whether an observation entered the final adjustment (False: rejected or check point).
    normalized_residuals : (m, 2)
        ``w = v / (sigma0 sigma sqrt(r))`` of used observations, 0 elsewhere.
    redundancy_numbers : (m, 2)
        ``r`` of used observations, 0 elsewhere.
    control_residuals_m : (n, 3)
        Adjusted minus given coordinates of control and check points (0 for tie points).
    sigma0, redundancy, n_equations, n_unknowns, iterations, converged, cost
        Whitened cost ``v'Pv``; ``sigma0 = sqrt(v'Pv / redundancy)``.
    datum
        ``"control"``, ``"fixed parameters"`` or ``"inner constraints"`` (free network).
    covariance_exterior : (k, 6, 6) or None
        ``sigma0^2 Q`` of X0, Y0, Z0 (m) and omega, phi, kappa (rad).
    covariance_points : (n, 3, 3) or None
    rms_image_mm : (k,), rms_point_mm : (n,)
        RMS of used image residuals per image and per point (0 where none).
    rejections
        Observations removed by data snooping, in order.
    timings
        Seconds per phase.
    calibration, covariance_calibration, calibration_radius_mm
        With self-calibration: per camera f, x0, y0 (mm), K1, K2, K3, P1, P2 (mm at the
        radius ``r0``: the conventional ``k1 = K1 / r0^2``, ``k2 = K2 / r0^4``,
        ``k3 = K3 / r0^6``, ``p1 = P1 / r0``, ``p2 = P2 / r0``), their covariance (c, 8, 8;
        zero rows for parameters not estimated; a parameter held by the rule with a prior
        carries its prior variance) and ``r0`` (mm).
    calibration_initial, calibration_sigma, calibration_correlation
        With self-calibration: the start values (c, 8), the standard deviations (c, 8; 0 for
        parameters not estimated, the prior's for those held by the rule) and each camera's
        correlation matrix (c, 8, 8) of the estimated parameters. The exterior orientation
        and point covariances include the uncertainty of parameters held by the rule
        (consider covariance, :func:`.statistics.consider_covariance`).
    calibration_estimated, calibration_held
        (c, 8) masks: parameters estimated in the final adjustment, and those held at their
        prior by the rule of :func:`adjust` (named in ``warnings``).
    calibration_exterior_correlations
        For each estimated parameter, its largest correlation with the common part of an
        exterior orientation element and with a single image's element; and, for held
        parameters, the correlation that held them (measured before holding).
    calibration_condition
        (c,) condition number of each camera's calibration correlation matrix (estimated
        parameters).
    cost_history
        ``(seconds, cost)`` after each accepted step of the last adjustment round (seconds
        from the start of that round's iterations).
    warnings
        Flagged conditions (free network, images left with few observations, ...).
    """

    position: FloatArray
    angles: FloatArray
    points: FloatArray
    residuals_mm: FloatArray
    residuals_px: FloatArray
    used: NDArray[np.bool_]
    normalized_residuals: FloatArray
    redundancy_numbers: FloatArray
    control_residuals_m: FloatArray
    check_intersected: NDArray[np.bool_]
    sigma0: float
    redundancy: int
    n_equations: int
    n_unknowns: int
    iterations: int
    converged: bool
    cost: float
    datum: str
    covariance_exterior: FloatArray | None
    covariance_points: FloatArray | None
    rms_image_mm: FloatArray
    rms_point_mm: FloatArray
    rejections: tuple[Rejection, ...]
    timings: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    cost_history: tuple[tuple[float, float], ...] = ()
    calibration: FloatArray | None = None
    covariance_calibration: FloatArray | None = None
    calibration_radius_mm: FloatArray | None = None
    calibration_initial: FloatArray | None = None
    calibration_sigma: FloatArray | None = None
    calibration_correlation: FloatArray | None = None
    calibration_estimated: NDArray[np.bool_] | None = None
    calibration_held: NDArray[np.bool_] | None = None
    calibration_exterior_correlations: tuple[CalibrationCorrelation, ...] = ()
    calibration_condition: FloatArray | None = None


# ----------------------------------------------------------------------------------------------
# Structure: observations sorted by point, Schur block pattern, sparse layout.


@dataclass
class _Structure:
    order: IntArray  # sorted position -> problem observation index
    oi: IntArray
    op: IntArray
    ptr: IntArray
    pair_block: IntArray
    diag_block: IntArray
    n_blocks: int
    block_i: IntArray
    block_k: IntArray
    csc_src: IntArray
    csc_indices: NDArray[np.int32]
    csc_indptr: NDArray[np.int32]
    csc_diag: IntArray  # position of each diagonal entry in the CSC data
    chunks: list[tuple[int, int, int, int, int]]  # (j0, j1, o0, o1, first pair) per thread


def _structure(
    oi: IntArray, op: IntArray, n: int, k: int, used: IntArray, threads: int = 1
) -> _Structure:
    sel = used[np.argsort(op[used], kind="stable")]
    oi_s = np.ascontiguousarray(oi[sel])
    op_s = np.ascontiguousarray(op[sel])
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(op_s, minlength=n), out=ptr[1:])
    keys = _kernels.pair_keys(ptr, oi_s, k)
    diag_keys = np.arange(k, dtype=np.int64) * (k + 1)
    uniq, inv = np.unique(np.concatenate([diag_keys, keys]), return_inverse=True)
    diag_block = inv[:k].astype(np.int64)
    pair_block = inv[k:].astype(np.int64)
    bi, bk = uniq // k, uniq % k
    # Scalar entries of the full symmetric matrix: upper blocks and their mirror images.
    r6 = np.repeat(np.arange(6), 6)
    c6 = np.tile(np.arange(6), 6)
    nb = len(uniq)
    src = np.arange(nb * 36).reshape(nb, 36)
    rows = (6 * bi)[:, None] + r6[None, :]
    cols = (6 * bk)[:, None] + c6[None, :]
    off = bi != bk
    all_rows = np.concatenate([rows.ravel(), cols[off].ravel()])
    all_cols = np.concatenate([cols.ravel(), rows[off].ravel()])
    all_src = np.concatenate([src.ravel(), src[off].ravel()])
    perm = np.lexsort((all_rows, all_cols))
    indices = all_rows[perm].astype(np.int32)
    colsorted = all_cols[perm]
    indptr = np.zeros(6 * k + 1, dtype=np.int32)
    np.cumsum(np.bincount(colsorted, minlength=6 * k), out=indptr[1:])
    diag = np.flatnonzero(indices == colsorted)
    # Split the points into `threads` ranges of about equal observation pairs.
    t = np.diff(ptr)
    pair_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(t * (t + 1) // 2, out=pair_ptr[1:])
    cuts = np.searchsorted(pair_ptr, np.linspace(0, pair_ptr[-1], max(threads, 1) + 1))
    cuts[0], cuts[-1] = 0, n
    chunks = [
        (int(a), int(b), int(ptr[a]), int(ptr[b]), int(pair_ptr[a]))
        for a, b in itertools.pairwise(cuts)
        if b > a
    ]
    return _Structure(
        order=sel,
        oi=oi_s,
        op=op_s,
        ptr=ptr,
        pair_block=pair_block,
        diag_block=diag_block,
        n_blocks=nb,
        block_i=bi,
        block_k=bk,
        csc_src=all_src[perm],
        csc_indices=indices,
        csc_indptr=indptr,
        csc_diag=diag,
        chunks=chunks,
    )


# ----------------------------------------------------------------------------------------------
# The state and one linearisation.


@dataclass
class _State:
    C: FloatArray
    ang: FloatArray
    X: FloatArray
    cal: FloatArray  # (c, 8): f, x0, y0, K1, K2, K3, P1, P2


@dataclass
class _Data:
    """Observations in the adjustment, aligned with the structure's sorted order."""

    obs: FloatArray
    sig: FloatArray
    cam: IntArray  # camera of each image
    r0: FloatArray  # normalising radius of each image's camera (mm)
    ctrl_idx: IntArray
    ctrl_xyz: FloatArray
    ctrl_sig: FloatArray  # inf where not given
    gnss_idx: IntArray
    gnss_xyz: FloatArray
    gnss_sig: FloatArray
    imu_idx: IntArray
    imu_ang: FloatArray
    imu_sig: FloatArray
    cal_prior: FloatArray  # (c, 8) prior values of the self-calibration parameters
    cal_w: FloatArray  # (c, 8) 1 / prior sigma of estimated parameters with a prior, else 0
    image_names: tuple[str, ...] = ()
    point_names: tuple[str, ...] = ()


def _wrap(a: FloatArray) -> FloatArray:
    out: FloatArray = (a + np.pi) % (2 * np.pi) - np.pi
    return out


def _robust_weights(lres: FloatArray, options: AdjustmentOptions) -> tuple[FloatArray, FloatArray]:
    """IRLS weight and robust cost per observation from its whitened 2D residual norm."""
    s2 = np.sum(lres * lres, axis=1)
    c = options.robust_threshold
    if options.robust == "huber":
        s = np.sqrt(s2)
        w = np.where(s <= c, 1.0, c / np.maximum(s, 1e-300))
        rho = np.where(s <= c, s2, 2 * c * s - c * c)
    elif options.robust == "cauchy":
        w = 1.0 / (1.0 + s2 / (c * c))
        rho = c * c * np.log1p(s2 / (c * c))
    else:
        w = np.ones_like(s2)
        rho = s2
    return w, rho


def _prior_terms(st: _State, d: _Data) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Whitened residuals of control, GNSS and IMU observations (finite-sigma components)."""
    lc = np.where(np.isfinite(d.ctrl_sig), (d.ctrl_xyz - st.X[d.ctrl_idx]) / d.ctrl_sig, 0.0)
    lg = (d.gnss_xyz - st.C[d.gnss_idx]) / d.gnss_sig
    la = _wrap(d.imu_ang - st.ang[d.imu_idx]) / d.imu_sig
    return lc, lg, la


def _calib_prior(st: _State, d: _Data) -> FloatArray:
    """Whitened residuals ``(prior - q) / sigma`` of the self-calibration priors (c, 8)."""
    out: FloatArray = (d.cal_prior - st.cal) * d.cal_w
    return out


_POOL: ThreadPoolExecutor | None = None


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="aerotri-bundle")
    return _POOL


def _map(fn: Callable[..., _T], chunks: list[tuple[int, int, int, int, int]]) -> list[_T]:
    """Run the (nogil) kernel wrapper ``fn`` on each chunk, in threads when more than one."""
    if len(chunks) == 1:
        return [fn(*chunks[0])]
    return list(_pool().map(lambda c: fn(*c), chunks))


def _residuals(
    st: _State,
    s: _Structure,
    d: _Data,
    R: FloatArray,
    dR: FloatArray,
    wt: FloatArray,
    jacobian: bool,
    calib: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray, tuple[FloatArray, ...], int]:
    """Whitened residuals, W (and Wq) blocks and the block sums over all threads' chunks."""
    m = len(d.obs)
    lres = np.zeros((m, 2))
    W = np.zeros((m, 6, 3)) if jacobian else np.zeros((0, 6, 3))
    Wq = np.zeros((m, 8, 3)) if (jacobian and calib) else np.zeros((0, 8, 3))
    cal = np.ascontiguousarray(st.cal[d.cam])

    def run(j0: int, j1: int, o0: int, o1: int, _c: int) -> tuple[object, ...]:
        out: tuple[object, ...] = _kernels.linearize(
            d.obs,
            d.sig,
            wt,
            s.oi,
            s.op,
            st.C,
            R,
            dR,
            cal,
            d.r0,
            st.X,
            jacobian,
            calib,
            o0,
            o1,
            lres,
            W,
            Wq,
        )
        return out

    parts = _map(run, s.chunks)
    behind = [int(p[7]) for p in parts if int(p[7]) >= 0]  # type: ignore[call-overload]
    sums = tuple(
        sum(np.asarray(p[i]) for p in parts[1:]) + np.asarray(parts[0][i]) for i in range(7)
    )
    return lres, W, Wq, sums, min(behind) if behind else -1


def _cost(st: _State, s: _Structure, d: _Data, options: AdjustmentOptions) -> float:
    R = rotation_matrix(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2])
    dR = np.zeros((len(R), 3, 3, 3))
    lres, _, _, _, behind = _residuals(st, s, d, R, dR, np.ones(len(d.obs)), False)
    if behind >= 0:
        return np.inf
    _, rho = _robust_weights(lres, options)
    lc, lg, la = _prior_terms(st, d)
    lq = _calib_prior(st, d)
    return float(rho.sum() + np.sum(lc**2) + np.sum(lg**2) + np.sum(la**2) + np.sum(lq**2))


@dataclass
class _Linear:
    lres: FloatArray
    wt: FloatArray
    U: FloatArray
    V: FloatArray
    W: FloatArray
    gc: FloatArray
    gp: FloatArray
    R: FloatArray
    d_rot: FloatArray
    cost: float
    Wq: FloatArray
    Uq: FloatArray
    Uqq: FloatArray
    gq: FloatArray
    lq: FloatArray  # (c, 8) whitened calibration prior residuals


def _linearize(
    st: _State, s: _Structure, d: _Data, options: AdjustmentOptions, calib: bool = False
) -> _Linear:
    R = rotation_matrix(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2])
    dR = np.ascontiguousarray(
        np.stack(rotation_derivatives(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2]), axis=1)
    )
    if options.robust == "none":
        wt = np.ones(len(d.obs))
    else:
        lres0, _, _, _, _ = _residuals(st, s, d, R, dR, np.ones(len(d.obs)), False)
        wt, _ = _robust_weights(lres0, options)
    lres, W, Wq, (U, V, gc, gp, Uq, Uqq, gq), behind = _residuals(st, s, d, R, dR, wt, True, calib)
    _, rho = _robust_weights(lres, options)
    if behind >= 0:
        i, j = int(s.oi[behind]), int(s.op[behind])
        where = (
            f" (point '{d.point_names[j]}' in image '{d.image_names[i]}')" if d.point_names else ""
        )
        raise DegenerateConfiguration(
            f"observation {int(s.order[behind])}{where}: point lies behind its image during "
            "adjustment"
        )
    lc, lg, la = _prior_terms(st, d)
    wc = np.where(np.isfinite(d.ctrl_sig), 1.0 / d.ctrl_sig**2, 0.0)
    for c in range(3):
        np.add.at(V[:, c, c], d.ctrl_idx, wc[:, c])
        np.add.at(gp[:, c], d.ctrl_idx, lc[:, c] * np.sqrt(wc[:, c]))
        np.add.at(U[:, c, c], d.gnss_idx, 1.0 / d.gnss_sig[:, c] ** 2)
        np.add.at(gc[:, c], d.gnss_idx, lg[:, c] / d.gnss_sig[:, c])
        np.add.at(U[:, 3 + c, 3 + c], d.imu_idx, 1.0 / d.imu_sig[:, c] ** 2)
        np.add.at(gc[:, 3 + c], d.imu_idx, la[:, c] / d.imu_sig[:, c])
    # Points outside the adjustment (check points, points left without observations) get an
    # identity block: no observation touches them, so their update is zero.
    idle = np.diff(s.ptr) == 0
    V[idle] = np.eye(3)
    gp[idle] = 0.0
    lq = _calib_prior(st, d)
    cost = float(rho.sum() + np.sum(lc**2) + np.sum(lg**2) + np.sum(la**2) + np.sum(lq**2))
    return _Linear(lres, wt, U, V, W, gc, gp, R, dR, cost, Wq, Uq, Uqq, gq, lq)


# ----------------------------------------------------------------------------------------------
# Datum.


def _nullspace(st: _State) -> tuple[FloatArray, FloatArray]:
    """The 7 similarity directions of the exterior orientation (6k x 7), angles scaled to m.

    A small similarity ``X -> X + t + delta x (X - Xc) + s (X - Xc)`` moves each centre by the
    same and turns every rotation by ``dR = [delta]x R``; the angle changes follow from
    ``dR = sum_a dR/da da`` by least squares. Angle rows are scaled by the mean distance of
    the centres from their centroid so that the constraint norm is in consistent units.
    """
    k = st.C.shape[0]
    Cc = st.C - st.C.mean(axis=0)
    R = rotation_matrix(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2])
    dRs = np.stack(rotation_derivatives(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2]), axis=-1)
    J = dRs.reshape(k, 9, 3)  # d vec(R) / d angles
    pinv = np.linalg.pinv(J)  # (k, 3, 9)
    H = np.zeros((k, 6, 7))
    for a in range(3):
        H[:, a, a] = 1.0
        e = np.zeros(3)
        e[a] = 1.0
        H[:, :3, 3 + a] = np.cross(e, Cc)
        E = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
        target = (E @ R).reshape(k, 9)
        H[:, 3:, 3 + a] = np.einsum("kij,kj->ki", pinv, target)
    H[:, :3, 6] = Cc
    scale = max(float(np.sqrt((Cc**2).sum(axis=1).mean())), 1.0)
    G = H.copy()
    G[:, 3:, :] *= scale
    return G.reshape(6 * k, 7), H.reshape(6 * k, 7)


def _datum_rank(pts: Sequence[tuple[FloatArray, FloatArray]]) -> int:
    """How many of the 7 similarity parameters (shift, rotation, scale) the given points fix:
    the rank of the stacked ``d(point)/d(tx, ty, tz, rx, ry, rz, s) = [I, -[x]x, x]`` rows of
    their given components (finite sigma), ``x`` about their centre (the linearised spatial
    similarity, e.g. Luhmann et al., Close-Range Photogrammetry, 2014, sec. 4.4.3)."""
    if not pts:
        return 0
    rows = []
    centre = np.mean([p for p, _ in pts], axis=0)
    for p, sig in pts:
        x = p - centre
        Jp = np.zeros((3, 7))
        Jp[:, :3] = np.eye(3)
        Jp[:, 3:6] = -np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
        Jp[:, 6] = x
        for c in range(3):
            if np.isfinite(sig[c]):
                rows.append(Jp[c])
    A = np.array(rows) if rows else np.zeros((0, 7))
    sv: FloatArray = (
        np.linalg.svd(A / max(np.abs(A).max(), 1.0), compute_uv=False) if len(A) else np.zeros(0)
    )
    return int(np.sum(sv > 1e-9 * (sv[0] if len(sv) else 1.0)))


def _check_datum(problem: BundleProblem, d: _Data, ctrl_points: FloatArray) -> None:
    """Raise when control and GNSS together do not fix the 7 similarity parameters."""
    pts = [(ctrl_points[i], d.ctrl_sig[i]) for i in range(len(d.ctrl_idx))]
    pts += [(problem.gnss_xyz[g], d.gnss_sig[g]) for g in range(len(d.gnss_idx))]
    if not pts:
        return
    rank = _datum_rank(pts)
    if rank < 7:
        n_full = int(np.sum(np.all(np.isfinite(d.ctrl_sig), axis=1)))
        raise DegenerateConfiguration(
            f"control: the control points and GNSS centres fix only {rank} of the 7 datum "
            f"parameters ({n_full} full control points; points on a line leave the rotation "
            "about it free, heights need 3 points not on a line)"
        )


# ----------------------------------------------------------------------------------------------
# Levenberg-Marquardt.


class _Solver:
    def __init__(
        self,
        s: _Structure,
        d: _Data,
        options: AdjustmentOptions,
        fixed: IntArray,
        inner: bool,
        k: int,
        cal_mask: NDArray[np.bool_],
    ) -> None:
        self.s = s
        self.d = d
        self.cal_mask = cal_mask  # (c, 8) parameters estimated
        self.border_off: tuple[IntArray, FloatArray, FloatArray] | None = None
        self.calib = bool(cal_mask.any())
        self.n_cam = int(cal_mask.shape[0])
        self.options = options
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
        self.pause_at_plateau = False
        self.paused = False
        self.statistical_stop: str | None = None
        self.cal_scale = np.ones((self.n_cam, 8))

    def reduced(
        self, lin: _Linear, lam: float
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

        parts = _map(part, self.s.chunks)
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
        self, lin: _Linear, Vinv: FloatArray, lam: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        k, c = self.k, self.n_cam
        cam = self.d.cam

        def part(j0: int, j1: int, _o0: int, _o1: int, _c0: int) -> tuple[FloatArray, ...]:
            out: tuple[FloatArray, ...] = _kernels.schur_calib(
                lin.W, lin.Wq, Vinv, lin.gp, self.s.ptr, self.s.oi, cam, c, j0, j1
            )
            return out

        parts = _map(part, self.s.chunks)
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
        # eliminated): :meth:`run` predicts the decrease with the same scale.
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
            S, rhs, M=M, rtol=self.options.pcg_tolerance, maxiter=self.options.pcg_max_iterations
        )
        if info != 0:
            raise NoConvergence(
                f"conjugate gradients: no convergence in {self.options.pcg_max_iterations} "
                "iterations on the reduced camera system"
            )
        out: FloatArray = x
        return out

    def solve(self, data: FloatArray, rhs: FloatArray, G: FloatArray | None) -> FloatArray:
        """Solve the (damped) reduced camera system (``rhs`` a vector or a matrix of columns),
        by the method chosen for this block."""
        method: str = self.options.linear_solver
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

    def _at_minimum(self, last_decrease: float, rate: float, cost: float) -> bool:
        """Whether a run shrinking its cost decrease by ``rate`` per step is within
        ``CRAWL_STATISTICAL_TOLERANCE`` sigma of the minimum (:meth:`run`)."""
        if not 0.0 < rate < 1.0 or last_decrease < 0:
            return False
        redundancy = self.redundancy()
        if redundancy <= 0:
            return False
        remaining = last_decrease * rate / (1.0 - rate)
        return remaining <= CRAWL_STATISTICAL_TOLERANCE**2 * cost / redundancy

    def run(self, st: _State) -> tuple[_State, _Linear, int, bool]:
        """Levenberg-Marquardt from ``st``; the last state, its linearisation, the iteration
        count and whether it converged.

        Besides the iteration limit it stops early (not converged; the reason in
        :attr:`failure`, the last step in :attr:`last_step`) when failure is clear:

        - *damping exploding*: ``DIVERGE_REJECTIONS`` trial steps in a row increased the cost
          (or put a point behind its image) although the Gauss-Newton model predicted a
          decrease of more than ``1e-8`` of the cost: the model does not describe the problem
          at this point (a start far off);
        - *crawling*: after ``CRAWL_MIN_ITERATIONS`` accepted steps, the cost decrease per
          step shrinks only by the factor ``r`` (the geometric mean over the last four steps)
          with ``0.5 < r < CRAWL_GROWING`` (linear, not Gauss-Newton's quadratic convergence;
          a clearly growing decrease is the damping giving way) while the
          relative decrease ``d`` is below ``CRAWL_PLATEAU`` (a plateau): at that rate
          ``log(ftol cost / d) / log r`` more steps are needed to bring the relative decrease
          ``d`` below the function tolerance, and more than twice the iterations left means it
          will not converge (a parameter direction the block hardly determines, along which
          the damped steps creep); the verdict must hold at ``CRAWL_CONFIRM`` accepted steps
          in a row. Not with a robust loss, whose iteratively reweighted steps converge
          linearly by design (Holland & Welsch 1977). A crawl that is already statistically at
          the minimum converges instead: near it the cost is ``F(x) = F* + (x - x*)' N (x -
          x*)`` with the normal matrix ``N``, and the estimate's covariance is ``sigma0^2
          N^-1``, so ``(F(x) - F*) / sigma0^2`` is the squared Mahalanobis distance to the
          minimum in the estimate's own uncertainty, the largest over all linear functions of
          the parameters of (their distance / their sigma)^2 (Cauchy-Schwarz). With the
          decrease shrinking by ``r`` per step, ``F(x) - F* ~ d_abs r / (1 - r)``; below
          ``CRAWL_STATISTICAL_TOLERANCE^2 sigma0^2`` (0.1 sigma) the run has converged for
          every purpose of the statistics (sigma0 from the current cost and the redundancy).

        The damping of the calibration parameters scales the diagonal of their reduced block
        (:meth:`_border`), and the predicted decrease ``dx' g + lam dx' D dx`` (Madsen,
        Nielsen and Tingleff 2004, sec. 3.2, with this ``D``) uses that same scale: predicted
        with the unreduced diagonal instead, a calibration step seemed to fall short of its
        prediction (gain ratio about 0.8 on a consumer block whose principal point goes with
        the attitudes), the damping fell by only 0.8 per step instead of 1/3 and the steps
        crept along the weak direction.
        """
        o = self.options
        lam = o.initial_damping
        nu = 2.0
        t_run = time.perf_counter()
        lin = _linearize(st, self.s, self.d, o, self.calib)
        self.history: list[tuple[float, float]] = [(time.perf_counter() - t_run, lin.cost)]
        self.failure: str | None = None
        self.paused = False
        # Exterior orientation and calibration of the last accepted states (the drift).
        self.recent: deque[tuple[FloatArray, FloatArray, FloatArray]] = deque(maxlen=11)
        self.recent.append((st.C, st.ang, st.cal))
        self.last_step: tuple[FloatArray, FloatArray, FloatArray] | None = None
        it = 0
        converged = False
        rejected = 0
        pred_first = 0.0
        decreases: list[float] = []
        crawl_verdicts = 0  # accepted steps in a row judged crawling
        while it < o.max_iterations:
            it += 1
            G = _nullspace(st)[0] if self.inner else None
            Vinv, data, rhs, (Seq, Sqq, bq) = self.reduced(lin, lam)
            if self.calib:
                # Bordered system: [S_ee S_eq; S_eq' S_qq] [de; dq] = [b_e; b_q].
                sol = self.solve(data, np.column_stack([rhs, Seq]), G)
                xb, Xq = sol[:, 0], sol[:, 1:]
                T = Sqq - Seq.T @ Xq
                try:
                    dq = scipy.linalg.solve(T, bq - Seq.T @ xb, assume_a="pos")
                except np.linalg.LinAlgError as exc:
                    raise DegenerateConfiguration(
                        "self-calibration parameters are not determined by this block"
                    ) from exc
                dc = (xb - Xq @ dq).reshape(self.k, 6)
                dq_cam = dq.reshape(self.n_cam, 8)
            else:
                dc = self.solve(data, rhs, G).reshape(self.k, 6)
                dq_cam = np.zeros((self.n_cam, 8))
            dq_img = np.ascontiguousarray(dq_cam[self.d.cam]) if self.calib else np.zeros((0, 8))
            dp = _kernels.back_substitute(
                lin.W, lin.Wq, Vinv, lin.gp, dc, dq_img, self.s.ptr, self.s.oi
            )
            new = _State(st.C + dc[:, :3], st.ang + dc[:, 3:], st.X + dp, st.cal + dq_cam)
            new_cost = _cost(new, self.s, self.d, o)
            # Predicted decrease of the Gauss-Newton model: dx'g + lam dx'D dx.
            Ud = np.clip(np.diagonal(lin.U, axis1=1, axis2=2), 1e-6, 1e32)
            Vd = np.clip(np.diagonal(lin.V, axis1=1, axis2=2), 1e-6, 1e32)
            g_dot = float(np.sum(dc * lin.gc) + np.sum(dp * lin.gp))
            pred = g_dot + lam * float(np.sum(Ud * dc * dc) + np.sum(Vd * dp * dp))
            if self.calib:
                gq = np.zeros((self.n_cam, 8))
                np.add.at(gq, self.d.cam, lin.gq)
                gq += self.d.cal_w * lin.lq
                # The damping that the bordered system was solved with (:meth:`_border`).
                Dq = self.cal_scale
                mask = self.cal_mask
                pred += float(np.sum((dq_cam * gq)[mask]) + lam * np.sum((Dq * dq_cam**2)[mask]))
            actual = lin.cost - new_cost
            rho = actual / pred if pred > 0 else -1.0
            step = float(np.sqrt(np.sum(dc**2) + np.sum(dp**2) + np.sum(dq_cam**2)))
            size = float(np.sqrt(np.sum(st.C**2) + np.sum(st.ang**2) + np.sum(st.X**2)))
            self.last_step = (dc, dq_cam, dp)
            if np.isfinite(new_cost) and rho > 1e-3:
                st = new
                self.recent.append((st.C, st.ang, st.cal))
                old_cost = lin.cost
                lin = _linearize(st, self.s, self.d, o, self.calib)
                self.history.append((time.perf_counter() - t_run, lin.cost))
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                rejected = 0
                small_cost = abs(old_cost - lin.cost) <= o.function_tolerance * max(
                    old_cost, 1e-300
                )
                small_step = step <= o.parameter_tolerance * (size + o.parameter_tolerance)
                grad = max(float(np.abs(lin.gc).max(initial=0.0)), float(np.abs(lin.gp).max()))
                if small_cost or small_step or grad <= o.gradient_tolerance:
                    converged = True
                    break
                decreases.append((old_cost - lin.cost) / max(old_cost, 1e-300))
                if self.pause_at_plateau and decreases[-1] < 1e-2:
                    self.paused = True  # for the caller's hold rule, then run again
                    break
                # IRLS (a robust loss) reweights every step and converges linearly by design:
                # the crawl rule, which reads linear convergence as failure, is for least
                # squares only.
                if o.early_stop and o.robust == "none" and len(decreases) >= CRAWL_MIN_ITERATIONS:
                    rate = (decreases[-1] / max(decreases[-5], 1e-300)) ** 0.25
                    need = 0.0
                    # A decrease that clearly grows (rate above CRAWL_GROWING) is the damping
                    # giving way, not a crawl; a steady one never reaches the tolerance.
                    if 0.5 < rate < CRAWL_GROWING and decreases[-1] < CRAWL_PLATEAU:
                        need = (
                            np.inf
                            if rate >= 1.0
                            else np.log(o.function_tolerance / decreases[-1]) / np.log(rate)
                        )
                    crawl_verdicts = crawl_verdicts + 1 if need > 2 * (o.max_iterations - it) else 0
                    if crawl_verdicts >= CRAWL_CONFIRM and self._at_minimum(
                        old_cost - lin.cost, rate, lin.cost
                    ):
                        converged = True
                        self.statistical_stop = (
                            f"converged within {CRAWL_STATISTICAL_TOLERANCE} sigma of the "
                            f"minimum after {it} iterations (cost decrease shrinking by "
                            f"{rate:.2f} per step)"
                        )
                        break
                    if crawl_verdicts >= CRAWL_CONFIRM:
                        self.failure = (
                            f"crawling: after {it} iterations the cost decrease per step "
                            f"shrinks only by a factor {rate:.2f} (relative decrease "
                            f"{decreases[-1]:.1e}); about {need:.0f} more iterations would "
                            f"be needed, {o.max_iterations - it} are left"
                        )
                        break
            else:
                if rejected == 0:
                    pred_first = pred / max(lin.cost, 1e-300)
                rejected += 1
                lam *= nu
                nu *= 2.0
                if step <= o.parameter_tolerance * (size + o.parameter_tolerance) or lam > 1e16:
                    converged = True  # no better point within rounding
                    break
                if o.early_stop and rejected >= DIVERGE_REJECTIONS and pred_first > 1e-8:
                    self.failure = (
                        f"diverging: {rejected} trial steps in a row increased the cost "
                        f"{'(or put points behind an image) ' if not np.isfinite(new_cost) else ''}"
                        f"although the linearised model predicted a decrease of "
                        f"{100 * pred_first:.2g} % of it; the damping grew to {lam:.1e}"
                    )
                    break
        if not converged and self.failure is None and not self.paused:
            self.failure = f"no convergence in {o.max_iterations} iterations"
        return st, lin, it, converged


# ----------------------------------------------------------------------------------------------
# The public entry point.


def _check_geometry(problem: BundleProblem, used: IntArray, ctrl_sig: FloatArray) -> list[str]:
    """Named errors for images with too few observations and blocks that fall apart.

    A block that falls into parts that share no points is accepted when every part has a
    datum of its own: its control points (``ctrl_sig``: the sigmas of the control still used,
    inf where not given) and GNSS centres fix all 7 similarity parameters
    (:func:`_datum_rank`); the control then ties the parts together in the object frame.
    Returns a note naming the parts for the warnings (empty for a connected block).
    """
    k, n = problem.n_images, problem.n_points
    oi, op = problem.obs_image[used], problem.obs_point[used]
    counts = np.bincount(oi, minlength=k)
    few = np.flatnonzero(counts < 3)
    if few.size:
        names = ", ".join(f"'{problem.image_names[i]}' ({counts[i]})" for i in few[:10])
        raise TooFewPoints(f"images with fewer than 3 observations: {names}")
    # Connected components of the bipartite image-point graph.
    graph = scipy.sparse.coo_matrix((np.ones(len(oi)), (oi, k + op)), shape=(k + n, k + n))
    _, comp_all = scipy.sparse.csgraph.connected_components(graph, directed=False)
    comp = comp_all[:k]
    labels = np.unique(comp)
    if labels.size <= 1:
        return []
    groups = [[problem.image_names[i] for i in np.flatnonzero(comp == c)] for c in labels]

    def shown(g: list[str]) -> str:
        return "[" + ", ".join(g[:5]) + (", ..." if len(g) > 5 else "") + "]"

    ctrl = np.flatnonzero(np.isfinite(ctrl_sig).any(axis=1))
    gnss_comp = comp[problem.gnss_image] if problem.gnss_image.size else np.zeros(0, np.int64)
    ranks = []
    for c in labels:
        pts = [(problem.control_xyz[j], ctrl_sig[j]) for j in ctrl if comp_all[k + j] == c]
        pts += [
            (problem.gnss_xyz[g], problem.gnss_sigma_m[g]) for g in np.flatnonzero(gnss_comp == c)
        ]
        ranks.append(_datum_rank(pts))
    if min(ranks) < 7:
        described = "; ".join(
            shown(g) + ("" if r == 7 else f" (control and GNSS fix {r} of its 7 datum parameters)")
            for g, r in zip(groups, ranks, strict=True)
        )
        raise DegenerateConfiguration(
            f"the block falls into {labels.size} parts that share no points: {described}; "
            "each part needs a datum of its own (3 control points not on a line) or common "
            "points with the others"
        )
    return [
        f"the block falls into {labels.size} parts that share no points, each fixed by its "
        f"own control: {'; '.join(shown(g) for g in groups)}"
    ]


def adjust(problem: BundleProblem, options: AdjustmentOptions | None = None) -> BundleResult:
    """Adjust a bundle block.

    Self-calibration priors
        Each estimated calibration parameter with a finite prior sigma is an observation
        ``prior = q`` with that sigma (its whitened residual enters the cost, a row of the
        normal equations and the redundancy); sigma 0 holds it at the prior value.

    Held calibration parameters
        When ``hold_undetermined``, the rule is applied once on the way (at the first accepted
        step whose relative cost decrease is below 1 %: the geometry is then that of the
        solution, while at a start from zero distortion the block is domed and f looks
        determined) and again at the solution, from the cofactor matrix ``Q`` of the bordered
        reduced system (points eliminated). A parameter ``q`` of camera ``c`` is held at its
        prior value and the block adjusted again without it when

        - its correlation with the common part of an exterior orientation element of the
          camera's images (their mean: the mean Z0 is the flying height) exceeds
          ``hold_correlation`` (0.95) in absolute value, and its relative cofactor sigma
          (``sqrt(Q_qq) / f`` for f, x0, y0; ``/ r0`` for K1-K3, P1-P2) exceeds
          ``hold_sigma_fraction`` (0.2 %): the block cannot tell it from the exterior
          orientation, and it would drift with it (PITFALLS.md: f drifts 1-2 % with the
          flying height on a flat nadir block); or
        - it has a finite prior sigma and ``sqrt(Q_qq)`` exceeds ``hold_information`` (0.9)
          times it: the block adds less than a quarter of the prior's weight.

        Each held parameter is named in the warnings with the number that held it, and
        ``calibration_held`` marks it. Estimated parameters whose correlation with the
        exterior orientation exceeds ``hold_correlation`` are named in the warnings too.

    Non-convergence
        A run that diverges or crawls stops early (:meth:`_Solver.run`) with a
        :class:`BundleNoConvergence` naming the largest updates (image and element,
        calibration parameter, point), the drift over the last steps and the weakest
        directions of the reduced system in named parameters.

    Parameters
    ----------
    problem : BundleProblem
    options : AdjustmentOptions, optional

    Returns
    -------
    BundleResult

    Raises
    ------
    TooFewPoints
        An image with fewer than 3 observations (named).
    DegenerateConfiguration
        The block falls into parts that share no points (named), control that does not fix
        the datum (e.g. all on a line), a point that is not determined.
    NoConvergence
        The adjustment did not converge within ``max_iterations`` or stopped early
        (:class:`BundleNoConvergence`, with its :class:`ConvergenceDiagnosis`).
    """
    o = options or AdjustmentOptions()
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    warnings: list[str] = []
    k, n, m = problem.n_images, problem.n_points, problem.n_observations
    role = problem.point_role
    is_check_obs = role[problem.obs_point] == PointRole.CHECK
    used_mask = ~is_check_obs
    ctrl_sig_all = problem.control_sigma_m.copy()
    ctrl_sig_all[role != PointRole.CONTROL] = np.inf

    fixed = sorted(
        {6 * i + p for i in o.fixed_images for p in range(6)}
        | {6 * i + p for i, p in o.fixed_parameters}
    )
    if any(not 0 <= x < 6 * k for x in fixed):
        raise ShapeMismatch("fixed_images/fixed_parameters: image or element out of range")
    fixed_arr = np.asarray(fixed, dtype=np.int64)

    n_cam = problem.focal_mm.shape[0]
    cal0 = np.array(problem.calibration_start)
    cal_mask = np.zeros((n_cam, 8), dtype=bool)
    for group in o.self_calibration:
        if group not in _GROUP_COLUMNS:
            raise ShapeMismatch(
                f"self_calibration: unknown group {group!r} (expected one of "
                f"{', '.join(_GROUP_COLUMNS)})"
            )
        cal_mask[:, list(_GROUP_COLUMNS[group])] = True
    cal_prior = np.array(problem.calibration_prior)
    cal_prior_sig = np.array(problem.calibration_prior_sigma)
    given_held = cal_mask & (cal_prior_sig == 0)  # held at the prior by the caller
    cal_mask &= ~given_held
    cal0[given_held] = cal_prior[given_held]
    cal_held = np.zeros_like(cal_mask)  # held by the rule (docstring)
    held_notes: list[CalibrationCorrelation] = []
    cal_initial = cal0.copy()
    obs_cam = problem.image_camera[problem.obs_image]
    radius = np.hypot(*(problem.obs_mm - problem.principal_point_mm[obs_cam]).T)
    r0_cam = np.maximum(
        np.array([radius[obs_cam == c].max(initial=0.0) for c in range(n_cam)]), 1.0
    )
    st = _State(problem.position.copy(), problem.angles.copy(), problem.points.copy(), cal0)
    rejections: list[Rejection] = []
    total_iterations = 0
    converged = False
    datum = "control"
    rounds = 0
    prechecked = False
    while True:
        used = np.flatnonzero(used_mask)
        for note in _check_geometry(problem, used, ctrl_sig_all):
            if note not in warnings:
                warnings.append(note)
        t0 = time.perf_counter()
        s = _structure(problem.obs_image, problem.obs_point, n, k, used, o.num_threads)
        timings["structure"] = timings.get("structure", 0.0) + time.perf_counter() - t0
        ctrl_idx = np.flatnonzero(np.isfinite(ctrl_sig_all).any(axis=1))
        d = _Data(
            obs=np.ascontiguousarray(problem.obs_mm[s.order]),
            sig=np.ascontiguousarray(problem.obs_sigma_mm[s.order]),
            cam=np.ascontiguousarray(problem.image_camera),
            r0=np.ascontiguousarray(r0_cam[problem.image_camera]),
            ctrl_idx=ctrl_idx,
            ctrl_xyz=problem.control_xyz[ctrl_idx],
            ctrl_sig=ctrl_sig_all[ctrl_idx],
            gnss_idx=problem.gnss_image,
            gnss_xyz=problem.gnss_xyz,
            gnss_sig=problem.gnss_sigma_m,
            imu_idx=problem.imu_image,
            imu_ang=problem.imu_angles,
            imu_sig=problem.imu_sigma_rad,
            cal_prior=cal_prior,
            cal_w=np.where(
                cal_mask & np.isfinite(cal_prior_sig) & (cal_prior_sig > 0),
                1.0 / np.where(cal_prior_sig > 0, cal_prior_sig, 1.0),
                0.0,
            ),
            image_names=problem.image_names,
            point_names=problem.point_names,
        )
        has_datum = bool(ctrl_idx.size or d.gnss_idx.size)
        if has_datum:
            _check_datum(problem, d, problem.control_xyz[ctrl_idx])
            datum = "control" if ctrl_idx.size else "gnss"
            if fixed_arr.size:
                datum += " + fixed parameters"
        elif fixed_arr.size:
            datum = "fixed parameters"
        else:
            datum = "inner constraints"
        # Points measured in a single image and without full control are not determined.
        n_img = np.zeros(n, dtype=np.int64)
        pairs = np.unique(s.op * k + s.oi)
        np.add.at(n_img, pairs // k, 1)
        full_ctrl = np.zeros(n, dtype=bool)
        full_ctrl[ctrl_idx] = np.all(np.isfinite(d.ctrl_sig), axis=1)
        bad = np.flatnonzero((role != PointRole.CHECK) & (n_img == 1) & ~full_ctrl)
        if bad.size:
            names = ", ".join(f"'{problem.point_names[j]}'" for j in bad[:10])
            if rounds == 0:
                raise TooFewPoints(
                    f"points measured in fewer than 2 images (and not full control): {names}"
                )
            # Rejections left these points in a single image: they leave the block too.
            used_mask &= ~np.isin(problem.obs_point, bad)
            warnings.append(
                f"{bad.size} point(s) left in a single image by rejections and dropped: {names}"
            )
            continue
        solver = _Solver(s, d, o, fixed_arr, datum == "inner constraints", k, cal_mask)
        t0 = time.perf_counter()
        solver.pause_at_plateau = solver.calib and o.hold_undetermined and not prechecked
        st, lin, its, converged = solver.run(st)
        timings["iterations"] = timings.get("iterations", 0.0) + time.perf_counter() - t0
        total_iterations += its
        if solver.paused:
            # The hold rule once on the way, when the cost first levels off (the geometry is
            # then that of the solution; at a start from zero distortion the block is domed
            # and f looks determined), so that the iterations do not creep along f / Z0.
            prechecked = True
            t0 = time.perf_counter()
            try:
                Q0: FloatArray | None = _cofactor(st, lin, solver, datum, "on the way")[0]
            except DegenerateConfiguration:
                Q0 = None
            timings["calibration check"] = time.perf_counter() - t0
            if Q0 is not None:
                cs0 = _calibration_stats(Q0, 1.0, k, d.cam, cal_mask, problem, _cal_scale(st, d))
                newly, notes = _undetermined(problem, cs0, cal_mask, cal_prior_sig, o)
                if newly.any():
                    cal_mask &= ~newly
                    cal_held |= newly
                    st.cal[newly] = cal_prior[newly]
                    held_notes.extend(notes)
                    warnings.extend(_held_messages(problem, notes, cal_prior, cs0))
                    continue
            solver.pause_at_plateau = False
            t0 = time.perf_counter()
            st, lin, its, converged = solver.run(st)
            timings["iterations"] += time.perf_counter() - t0
            total_iterations += its
        if not converged:
            raise _no_convergence(problem, solver, st, lin, its)
        if solver.statistical_stop and solver.statistical_stop not in warnings:
            warnings.append(f"adjustment {solver.statistical_stop}")
        consider = np.where(
            cal_held & np.isfinite(cal_prior_sig) & (cal_prior_sig > 0), cal_prior_sig, 0.0
        )
        stats = _statistics(problem, st, s, d, lin, solver, o, datum, timings, consider)
        if solver.calib and o.hold_undetermined and stats.cal is not None:
            newly, notes = _undetermined(problem, stats.cal, cal_mask, cal_prior_sig, o)
            if newly.any():
                cal_mask &= ~newly
                cal_held |= newly
                st.cal[newly] = cal_prior[newly]
                held_notes.extend(notes)
                warnings.extend(_held_messages(problem, notes, cal_prior, stats.cal))
                continue  # adjust again with the held parameters fixed
        rounds += 1
        if not o.blunder_detection or len(rejections) >= o.max_rejections:
            break
        new = _snoop(problem, s, d, stats, o, len(rejections))
        if not new:
            break
        for rej in new:
            rejections.append(rej)
            if rej.kind == "image":
                used_mask[rej.observation] = False
            else:
                ctrl_sig_all[problem.point_names.index(rej.point)] = np.inf
                warnings.append(
                    f"control point '{rej.point}' rejected (normalised residual "
                    f"{rej.normalized_residual:.1f}); kept as a tie point"
                )
    if datum == "inner constraints":
        warnings.append("no control and no GNSS: free network adjusted with inner constraints")
    if stats.cal is not None:
        for x in stats.cal.correlations:
            if x.image is None and abs(x.correlation) > o.hold_correlation:
                ci = problem.camera_names.index(x.camera)
                p_ = CALIBRATION_PARAMETERS.index(x.parameter)
                warnings.append(
                    f"camera '{x.camera}': self-calibration parameter {x.parameter} is "
                    f"correlated {x.correlation:+.4f} with the mean {x.element} of its "
                    f"{x.images} images; estimated with sigma {stats.cal.sd[ci, p_]:.3g} "
                    f"{CALIBRATION_UNITS[p_]}"
                )
    counts = np.bincount(problem.obs_image[used_mask], minlength=k)
    for i in np.flatnonzero(counts < 6):
        warnings.append(f"image '{problem.image_names[i]}' has only {counts[i]} observations")

    # Check points: intersected from their measurements in the adjusted images.
    points = st.X.copy()
    check_ok = np.zeros(n, dtype=bool)
    residuals = np.zeros((m, 2))
    residuals[s.order] = stats.v_mm
    check_pts = np.flatnonzero(role == PointRole.CHECK)
    if check_pts.size:
        t0 = time.perf_counter()
        obs_c = np.flatnonzero(is_check_obs)
        pc = problem.obs_point[obs_c]
        n_imgs = np.array([len(np.unique(problem.obs_image[obs_c][pc == j])) for j in check_pts])
        good = check_pts[n_imgs >= 2]
        for j in check_pts[n_imgs < 2]:
            warnings.append(f"check point '{problem.point_names[j]}' is in fewer than 2 images")
        if good.size:
            sel = obs_c[np.isin(pc, good)]
            local = np.searchsorted(good, problem.obs_point[sel])
            Rk = rotation_matrix(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2])
            cam = problem.image_camera
            res = intersect(
                image_mm=problem.obs_mm[sel],
                point_index=local,
                image_index=problem.obs_image[sel],
                position=st.C,
                rotation=Rk,
                focal_mm=st.cal[cam, 0],
                principal_point_mm=st.cal[cam, 1:3],
                weights=1.0 / problem.obs_sigma_mm[sel] ** 2,
            )
            points[good] = res.points
            check_ok[good] = True
            residuals[sel] = res.residuals
            if stats.qcc is not None and stats.cov_p is not None:
                stats.cov_p[good] = _check_point_covariance(
                    problem,
                    st,
                    d,
                    sel,
                    local,
                    res.points,
                    stats.qcc,
                    stats.sigma0,
                    solver.calib,
                )
        timings["check points"] = time.perf_counter() - t0
    ctrl_res = np.zeros((n, 3))
    cp = np.flatnonzero((role == PointRole.CONTROL) | check_ok)
    ctrl_res[cp] = points[cp] - problem.control_xyz[cp]

    used_final = used_mask.copy()
    wn = np.zeros((m, 2))
    rn = np.zeros((m, 2))
    wn[s.order] = stats.w
    rn[s.order] = stats.r
    v2 = np.sum(residuals**2, axis=1)
    cnt_i = np.bincount(problem.obs_image[used_final], minlength=k)
    rms_i = np.sqrt(
        np.bincount(problem.obs_image[used_final], weights=v2[used_final], minlength=k)
        / np.maximum(2 * cnt_i, 1)
    )
    cnt_p = np.bincount(problem.obs_point[used_final], minlength=n)
    rms_p = np.sqrt(
        np.bincount(problem.obs_point[used_final], weights=v2[used_final], minlength=n)
        / np.maximum(2 * cnt_p, 1)
    )
    timings["total"] = time.perf_counter() - t_start
    cov_e = stats.cov_e
    cov_p = stats.cov_p
    has_cal = solver.calib or bool(cal_held.any())
    return BundleResult(
        position=readonly(st.C),
        angles=readonly(st.ang),
        points=readonly(points),
        residuals_mm=readonly(residuals),
        residuals_px=readonly(residuals / problem.obs_mm_per_px[:, None]),
        used=used_final,
        normalized_residuals=readonly(wn),
        redundancy_numbers=readonly(rn),
        control_residuals_m=readonly(ctrl_res),
        check_intersected=check_ok,
        sigma0=float(stats.sigma0),
        redundancy=int(stats.redundancy),
        n_equations=int(stats.n_equations),
        n_unknowns=int(stats.n_unknowns),
        iterations=total_iterations,
        converged=converged,
        cost=float(stats.cost),
        datum=datum,
        covariance_exterior=None if cov_e is None else readonly(cov_e),
        covariance_points=None if cov_p is None else readonly(cov_p),
        rms_image_mm=readonly(rms_i),
        rms_point_mm=readonly(rms_p),
        rejections=tuple(rejections),
        timings=timings,
        warnings=tuple(warnings),
        cost_history=tuple(solver.history),
        calibration=readonly(st.cal) if has_cal else None,
        covariance_calibration=(
            None
            if not has_cal
            else readonly(stats.cov_q if stats.cov_q is not None else np.zeros((n_cam, 8, 8)))
        ),
        calibration_radius_mm=readonly(r0_cam) if has_cal else None,
        **_calibration_fields(
            has_cal,
            stats,
            cal_initial,
            cal_mask,
            cal_held,
            held_notes,
            consider,
        ),
    )


@dataclass
class _Stats:
    sigma0: float
    redundancy: int
    n_equations: int
    n_unknowns: int
    cost: float
    v_mm: FloatArray
    w: FloatArray
    r: FloatArray
    w_ctrl: FloatArray
    v_ctrl: FloatArray
    cov_e: FloatArray | None = None
    cov_p: FloatArray | None = None
    qcc: FloatArray | None = None
    cov_q: FloatArray | None = None
    cal: _CalStats | None = None


def _reduced_index(k: int, cam: IntArray, calib: bool) -> NDArray[np.int64]:
    """Indices ``(k, R)`` of each image's reduced parameters: its exterior orientation
    ``6 i .. 6 i + 5`` and, with self-calibration, its camera's ``6 k + 8 c .. + 7``."""
    eo = 6 * np.arange(k)[:, None] + np.arange(6)[None, :]
    if not calib:
        return np.ascontiguousarray(eo)
    cal = 6 * k + 8 * cam[:, None] + np.arange(8)[None, :]
    return np.ascontiguousarray(np.concatenate([eo, cal], axis=1))


def _reduced_columns(calib: bool) -> NDArray[np.int64]:
    """Design-row columns of the reduced parameters followed by the point's."""
    cols = list(range(6)) + (list(range(6, 14)) if calib else []) + [14, 15, 16]
    return np.asarray(cols, dtype=np.int64)


def _check_point_covariance(
    problem: BundleProblem,
    st: _State,
    d: _Data,
    sel: IntArray,
    local: IntArray,
    X: FloatArray,
    Q: FloatArray,
    sigma0: float,
    calib: bool,
) -> FloatArray:
    """Covariance of intersected check points with the adjusted images' own uncertainty
    (:func:`.statistics.intersected_point_covariances` on the check observations' design
    rows), each image's reduced parameters ``e_i`` from the cofactor matrix ``Q``."""
    R = rotation_matrix(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2])
    dR = np.ascontiguousarray(
        np.stack(rotation_derivatives(st.ang[:, 0], st.ang[:, 1], st.ang[:, 2]), axis=1)
    )
    oi = problem.obs_image[sel]
    A = _kernels.design_rows(
        np.ascontiguousarray(problem.obs_mm[sel]),
        np.ascontiguousarray(problem.obs_sigma_mm[sel]),
        oi,
        local,
        st.C,
        R,
        dR,
        np.ascontiguousarray(st.cal[d.cam]),
        d.r0,
        np.ascontiguousarray(X),
    )[:, :, _reduced_columns(calib)]
    nr = A.shape[2] - 3
    ridx = _reduced_index(problem.n_images, d.cam, calib)
    return statistics.intersected_point_covariances(
        A[:, :, :nr], A[:, :, nr:], local, oi, ridx, Q, sigma0, X.shape[0]
    )


def _cofactor(
    st: _State, lin: _Linear, solver: _Solver, datum: str, where: str = "at the solution"
) -> tuple[FloatArray, FloatArray]:
    """The dense cofactor matrix ``Q`` of the (bordered) reduced system
    (:func:`.statistics.cofactor_matrix`; a free network under inner constraints on the
    exterior orientation) and ``V^-1``."""
    s, k, calib = solver.s, solver.k, solver.calib
    Vinv, data, _, (Seq, Sqq, _) = solver.reduced(lin, 0.0)
    N = scipy.sparse.csc_matrix((data, s.csc_indices, s.csc_indptr), shape=(6 * k, 6 * k))
    M = N.toarray()
    nq = 8 * solver.n_cam if calib else 0
    if calib:
        M = np.block([[M, Seq], [Seq.T, Sqq]])
    inner = None
    if datum == "inner constraints":
        G, H = (np.vstack([x, np.zeros((nq, 7))]) for x in _nullspace(st))
        inner = (G, H)
    held = np.concatenate([solver.fixed_mask, ~solver.cal_mask.reshape(-1)[:nq]])
    Q = statistics.cofactor_matrix(
        M, inner=inner, held=held, singular_message=f"reduced camera system is singular {where}"
    )
    return Q, Vinv


def _statistics(
    problem: BundleProblem,
    st: _State,
    s: _Structure,
    d: _Data,
    lin: _Linear,
    solver: _Solver,
    o: AdjustmentOptions,
    datum: str,
    timings: dict[str, float],
    consider_sd: FloatArray | None = None,
) -> _Stats:
    """sigma0, redundancy, residuals, covariances and normalised residuals at the solution.

    ``consider_sd (c, 8)``: the prior standard deviations of calibration parameters held at
    their prior by the hold rule (0 elsewhere); the reported covariances carry their
    uncertainty (:func:`.statistics.consider_covariance`), the tests (redundancy numbers, the
    hold rule) do not.
    """
    t0 = time.perf_counter()
    k, n = problem.n_images, problem.n_points
    calib = solver.calib
    active_points = np.zeros(n, dtype=bool)
    active_points[s.op] = True
    n_eq, n_unknowns, defect = solver.counts()
    redundancy = n_eq - n_unknowns + defect
    if redundancy <= 0:
        raise DegenerateConfiguration(
            f"no redundancy: {n_eq} observation equations for {n_unknowns - defect} unknowns"
        )
    lres = lin.lres
    vpv = float(np.sum(lin.wt[:, None] * lres**2))
    lc, lg, la = _prior_terms(st, d)
    vpv += float(np.sum(lc**2) + np.sum(lg**2) + np.sum(la**2))
    vpv += float(np.sum(_calib_prior(st, d) ** 2))
    sigma0 = float(np.sqrt(vpv / redundancy))
    v_mm = lres * d.sig
    out = _Stats(
        sigma0=sigma0,
        redundancy=redundancy,
        n_equations=n_eq,
        n_unknowns=n_unknowns,
        cost=vpv,
        v_mm=v_mm,
        w=np.zeros_like(lres),
        r=np.zeros_like(lres),
        w_ctrl=np.zeros((len(d.ctrl_idx), 3)),
        v_ctrl=np.where(np.isfinite(d.ctrl_sig), st.X[d.ctrl_idx] - d.ctrl_xyz, 0.0),
    )
    need_q = o.compute_covariance or o.blunder_detection or calib
    if not need_q:
        return out
    Q, Vinv = _cofactor(st, lin, solver, datum)
    ridx = _reduced_index(k, d.cam, calib)
    Wr = np.ascontiguousarray(np.concatenate([lin.W, lin.Wq], axis=1)) if calib else lin.W
    Qpp = _kernels.point_covariances(Wr, Vinv, Q, s.ptr, s.oi, ridx)
    Qr, Qppr = Q, Qpp  # reported: with the uncertainty of held parameters
    if calib and consider_sd is not None and np.any(consider_sd > 0):
        Qr = statistics.consider_covariance(
            Q, solver.border_off, 6 * k, consider_sd / max(sigma0, 1e-12)
        )
        Qppr = _kernels.point_covariances(Wr, Vinv, Qr, s.ptr, s.oi, ridx)
    if o.compute_covariance:
        idx = np.arange(k)[:, None] * 6 + np.arange(6)[None, :]
        out.cov_e = sigma0**2 * Qr[idx[:, :, None], idx[:, None, :]]
        cov_p = np.zeros((n, 3, 3))
        cov_p[active_points] = sigma0**2 * Qppr[active_points]
        out.cov_p = cov_p
        out.qcc = Qr
    if calib:
        ci = 6 * k + 8 * np.arange(solver.n_cam)[:, None] + np.arange(8)[None, :]
        out.cov_q = sigma0**2 * Qr[ci[:, :, None], ci[:, None, :]]
        out.cal = _calibration_stats(
            Q, sigma0, k, d.cam, solver.cal_mask, problem, _cal_scale(st, d)
        )
    timings["covariance"] = timings.get("covariance", 0.0) + time.perf_counter() - t0
    if o.blunder_detection:
        t1 = time.perf_counter()
        A = _kernels.design_rows(
            d.obs,
            d.sig,
            s.oi,
            s.op,
            st.C,
            lin.R,
            lin.d_rot,
            np.ascontiguousarray(st.cal[d.cam]),
            d.r0,
            st.X,
        )
        A = np.ascontiguousarray(A[:, :, _reduced_columns(calib)])
        aqa = _kernels_stats.observation_cofactors(A, Wr, Vinv, Qpp, Q, s.ptr, s.oi, ridx, lin.wt)
        out.r = statistics.redundancy_numbers(aqa)
        out.w = statistics.normalized_residuals(np.sqrt(lin.wt)[:, None] * lres, sigma0, out.r)
        # Control: whitened residual (given - X)/sigma, r = 1 - Qpp_cc / sigma^2.
        qd = np.diagonal(Qpp[d.ctrl_idx], axis1=1, axis2=2)
        rc = statistics.direct_redundancy_numbers(qd, d.ctrl_sig)
        out.w_ctrl = statistics.normalized_residuals(lc, sigma0, rc)
        timings["snooping"] = timings.get("snooping", 0.0) + time.perf_counter() - t1
    return out


def _snoop(
    problem: BundleProblem,
    s: _Structure,
    d: _Data,
    stats: _Stats,
    o: AdjustmentOptions,
    n_rejected: int,
) -> list[Rejection]:
    """Rejections of this round (:func:`.statistics.snooping_rejections`), named."""
    w, wc, v_mm = stats.w, stats.w_ctrl, stats.v_mm
    crit = statistics.snooping_critical_value(
        n_tests=w.size + int(np.isfinite(d.ctrl_sig).sum()),
        alpha=o.alpha,
        critical_value=o.critical_value,
    )
    c, rows = statistics.snooping_rejections(w, wc, s.op, crit, o.max_rejections - n_rejected)
    if c is not None:
        j = int(d.ctrl_idx[c])
        return [
            Rejection(
                kind="control",
                observation=j,
                image=None,
                point=problem.point_names[j],
                normalized_residual=float(np.abs(wc[c]).max()),
                residual=tuple(float(x) for x in stats.v_ctrl[c]),
            )
        ]
    return [
        Rejection(
            kind="image",
            observation=int(s.order[a]),
            image=problem.image_names[int(s.oi[a])],
            point=problem.point_names[int(s.op[a])],
            normalized_residual=float(np.abs(w[a]).max()),
            residual=(float(v_mm[a, 0]), float(v_mm[a, 1])),
        )
        for a in rows
    ]


# ----------------------------------------------------------------------------------------------
# Self-calibration: correlations, held parameters, result fields.


@dataclass
class _CalStats:
    sd_cofactor: FloatArray  # (c, 8) sqrt(Q_pp), before the sigma0 scaling
    sd: FloatArray  # (c, 8) sigma0 sqrt(Q_pp)
    corr: FloatArray  # (c, 8, 8)
    common: FloatArray  # (c, 8) largest |correlation| with a common exterior element
    common_element: IntArray  # (c, 8) that element
    correlations: list[CalibrationCorrelation]
    condition: FloatArray  # (c,)
    sd_relative: FloatArray  # (c, 8) sd_cofactor / (f for f, x0, y0; r0 for K, P)


def _calibration_stats(
    Q: FloatArray,
    sigma0: float,
    k: int,
    cam: IntArray,
    mask: NDArray[np.bool_],
    problem: BundleProblem,
    scale: FloatArray,
) -> _CalStats:
    """Standard deviations, correlations and the correlations with the exterior orientation
    of the calibration parameters (:func:`.statistics.calibration_correlations`), from the
    cofactor matrix ``Q`` of the bordered reduced system (exterior orientation ``0 .. 6k``,
    then 8 per camera): for each estimated parameter its largest correlation with the mean of
    an exterior element over the camera's images, and with a single image's."""
    cc = statistics.calibration_correlations(Q, k, cam, mask)
    c = mask.shape[0]
    common = np.zeros((c, 8))
    common_el = np.zeros((c, 8), dtype=np.int64)
    found: list[CalibrationCorrelation] = []
    for ci in range(c):
        if not cc.images[ci] or not cc.estimated[ci].any():
            continue
        cname = problem.camera_names[ci]
        for p in np.flatnonzero(cc.estimated[ci]):
            cm = cc.with_mean[ci, p]
            e = int(np.argmax(np.abs(cm)))
            common[ci, p] = abs(cm[e])
            common_el[ci, p] = e
            found.append(
                CalibrationCorrelation(
                    camera=cname,
                    parameter=CALIBRATION_PARAMETERS[p],
                    element=EXTERIOR_ELEMENTS[e],
                    image=None,
                    images=int(cc.images[ci]),
                    correlation=float(cm[e]),
                )
            )
            found.append(
                CalibrationCorrelation(
                    camera=cname,
                    parameter=CALIBRATION_PARAMETERS[p],
                    element=EXTERIOR_ELEMENTS[int(cc.image_element[ci, p])],
                    image=problem.image_names[int(cc.image[ci, p])],
                    images=1,
                    correlation=float(cc.with_image[ci, p]),
                )
            )
    return _CalStats(
        sd_cofactor=cc.sd_cofactor,
        sd=sigma0 * cc.sd_cofactor,
        corr=cc.corr,
        common=common,
        common_element=common_el,
        correlations=found,
        condition=cc.condition,
        sd_relative=cc.sd_cofactor / scale,
    )


def _cal_scale(st: _State, d: _Data) -> FloatArray:
    """(c, 8) scale of each parameter's sigma for the hold rule: f for f, x0, y0 (relative
    focal length, angle); the normalising radius r0 for K1-K3, P1-P2 (displacement at r0
    relative to r0)."""
    c = st.cal.shape[0]
    r0 = np.ones(c)
    r0[d.cam] = d.r0
    f = np.abs(st.cal[:, 0])
    return np.column_stack([f, f, f, r0, r0, r0, r0, r0])


def _undetermined(
    problem: BundleProblem,
    cs: _CalStats,
    mask: NDArray[np.bool_],
    prior_sigma: FloatArray,
    o: AdjustmentOptions,
) -> tuple[NDArray[np.bool_], list[CalibrationCorrelation]]:
    """The estimated calibration parameters that the block does not determine (the rule of
    :func:`adjust`), and for each the correlation that held it (``correlation`` NaN when held
    for the information rule: then ``element`` is ``"prior"`` and ``images`` 0)."""
    finite = np.isfinite(prior_sigma) & (prior_sigma > 0)
    ratio = np.where(finite, cs.sd_cofactor / np.where(finite, prior_sigma, 1.0), 0.0)
    by_corr = mask & (cs.common > o.hold_correlation) & (cs.sd_relative > o.hold_sigma_fraction)
    by_info = mask & finite & (ratio > o.hold_information) & ~by_corr
    notes: list[CalibrationCorrelation] = []
    for ci, p in zip(*np.nonzero(by_corr | by_info), strict=True):
        imgs = int(np.sum(problem.image_camera == ci))
        if by_corr[ci, p]:
            e = int(cs.common_element[ci, p])
            r = next(
                x.correlation
                for x in cs.correlations
                if x.camera == problem.camera_names[ci]
                and x.parameter == CALIBRATION_PARAMETERS[p]
                and x.image is None
            )
            notes.append(
                CalibrationCorrelation(
                    camera=problem.camera_names[ci],
                    parameter=CALIBRATION_PARAMETERS[p],
                    element=EXTERIOR_ELEMENTS[e],
                    image=None,
                    images=imgs,
                    correlation=r,
                )
            )
        else:
            notes.append(
                CalibrationCorrelation(
                    camera=problem.camera_names[ci],
                    parameter=CALIBRATION_PARAMETERS[p],
                    element="prior",
                    image=None,
                    images=0,
                    correlation=float(ratio[ci, p]),
                )
            )
    return by_corr | by_info, notes


def _held_messages(
    problem: BundleProblem,
    notes: list[CalibrationCorrelation],
    prior: FloatArray,
    cs: _CalStats,
) -> list[str]:
    out = []
    for x in notes:
        ci = problem.camera_names.index(x.camera)
        p = CALIBRATION_PARAMETERS.index(x.parameter)
        val = f"{prior[ci, p]:.6g} {CALIBRATION_UNITS[p]}"
        if x.element == "prior":
            why = (
                f"its a-posteriori sigma is {x.correlation:.2f} of its prior sigma: the block "
                "adds little to the prior"
            )
        else:
            trap = {
                "Z0": " (the focal length / flying height trap)",
                "omega": " (the principal point / attitude trap)",
                "phi": " (the principal point / attitude trap)",
            }.get(x.element, "")
            why = (
                f"correlation {x.correlation:+.3f} with the mean {x.element} of its "
                f"{x.images} images{trap}"
            )
        out.append(
            f"camera '{x.camera}': self-calibration parameter {x.parameter} is not determined "
            f"by the block and was held at its prior {val}: {why}"
        )
    return out


class _CalibrationFields(TypedDict, total=False):
    calibration_initial: FloatArray
    calibration_sigma: FloatArray
    calibration_correlation: FloatArray
    calibration_estimated: NDArray[np.bool_]
    calibration_held: NDArray[np.bool_]
    calibration_exterior_correlations: tuple[CalibrationCorrelation, ...]
    calibration_condition: FloatArray


def _calibration_fields(
    calib: bool,
    stats: _Stats,
    initial: FloatArray,
    mask: NDArray[np.bool_],
    held: NDArray[np.bool_],
    held_notes: list[CalibrationCorrelation],
    consider_sd: FloatArray,
) -> _CalibrationFields:
    if not calib:
        return {}
    cs = stats.cal
    c = mask.shape[0]
    sd = cs.sd if cs is not None else np.zeros((c, 8))
    # A parameter held at its prior is known to its prior's sigma
    # (:func:`.statistics.consider_covariance`).
    sd = np.where(consider_sd > 0, consider_sd, sd)
    return {
        "calibration_initial": readonly(initial),
        "calibration_sigma": readonly(sd),
        "calibration_correlation": readonly(cs.corr if cs is not None else np.zeros((c, 8, 8))),
        "calibration_estimated": mask.copy(),
        "calibration_held": held.copy(),
        "calibration_exterior_correlations": tuple(
            (cs.correlations if cs is not None else []) + held_notes
        ),
        "calibration_condition": readonly(cs.condition if cs is not None else np.ones(c)),
    }


# ----------------------------------------------------------------------------------------------
# Non-convergence: which parameters or images are to blame.


def _parameter_names(problem: BundleProblem) -> list[str]:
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


def _describe_direction(v: FloatArray, problem: BundleProblem, names: list[str]) -> str:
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


def _no_convergence(
    problem: BundleProblem, solver: _Solver, st: _State, lin: _Linear, its: int
) -> BundleNoConvergence:
    """The error of a failed run with its :class:`ConvergenceDiagnosis`.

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
    names = _parameter_names(problem)
    _, data, _, (Seq, Sqq, _) = solver.reduced(lin, 0.0)
    diag = np.concatenate(
        [data[solver.s.csc_diag], np.diag(Sqq) if solver.calib else np.ones(8 * c)]
    )
    mask = np.concatenate([~solver.fixed_mask, solver.cal_mask.reshape(-1)])

    def top(x: FloatArray, how_many: int) -> tuple[ParameterUpdate, ...]:
        """The largest normalised entries: ``how_many`` exterior orientation elements, then
        the three largest calibration parameters (always named: they are the usual
        suspects)."""
        z = np.abs(x) * np.sqrt(np.clip(diag, 0.0, None)) * mask
        z_eo = z.copy()
        z_eo[6 * k :] = 0.0
        z_q = z.copy()
        z_q[: 6 * k] = 0.0
        units = list(_EO_UNITS) * k + list(CALIBRATION_UNITS) * c
        return tuple(
            ParameterUpdate(
                parameter=names[a], update=float(x[a]), unit=units[a], normalized=float(z[a])
            )
            for a in list(np.argsort(-z_eo)[:how_many]) + list(np.argsort(-z_q)[:3])
            if z[a] > 0
        )

    updates: tuple[ParameterUpdate, ...] = ()
    if solver.last_step is not None:
        dc, dq, dp = solver.last_step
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
    C0, ang0, cal0 = solver.recent[0]
    change = np.concatenate(
        [
            np.column_stack([st.C - C0, _wrap(st.ang - ang0)]).reshape(-1),
            (st.cal - cal0).reshape(-1),
        ]
    )
    changes = top(change, 3)
    condition: float | None = None
    weakest: list[str] = []
    n_eo = 6 * k
    S = scipy.sparse.csc_matrix(
        (data, solver.s.csc_indices, solver.s.csc_indptr), shape=(n_eo, n_eo)
    )
    border = scipy.sparse.csc_matrix(Seq) if solver.calib else None
    corner = scipy.sparse.csc_matrix(Sqq if solver.calib else np.eye(8 * c))
    w = vecs = None
    if n_eo + 8 * c <= DENSE_EIGEN_LIMIT:
        M = S.toarray()
        if solver.inner:
            G = _nullspace(st)[0]
            M += G @ G.T
        full = np.eye(n_eo + 8 * c)
        full[:n_eo, :n_eo] = M
        if solver.calib:
            full[:n_eo, n_eo:] = Seq
            full[n_eo:, :n_eo] = Seq.T
            full[n_eo:, n_eo:] = Sqq
        dd = np.sqrt(np.clip(np.diag(full), 1e-300, None))
        w, vecs = np.linalg.eigh(full / np.outer(dd, dd))
        condition = float(w[-1] / max(w[0], 1e-300 * w[-1]))
    elif not solver.inner:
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
                f"eigenvalue {w[a]:.2e}: " + _describe_direction(vecs[:, a], problem, names)
            )
    reason = solver.failure or "no convergence"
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
        msg += f"; largest changes over the last {len(solver.recent) - 1} steps: " + ", ".join(
            fmt(u) for u in changes
        )
    if condition is not None:
        msg += f"; reduced system condition {condition:.2e}, weakest directions: " + "; ".join(
            weakest
        )
    return BundleNoConvergence(msg, diagnosis)
