"""Variance components of the observation groups, and control points tested as a whole.

Variance components (Förstner, "Ein Verfahren zur Schätzung von Varianz- und
Kovarianzkomponenten", AVN 86, 1979; Koch, "Parameter estimation and hypothesis testing in
linear models", 2nd ed. 1999, sec. 3.7.4, the iterated estimates): for each group ``g`` of
observations with a priori sigmas ``sigma_i``, residuals ``v_i`` and redundancy numbers
``r_i = (Q_vv P)_ii`` (their sum ``r_g`` is the group's share of the redundancy),

    s_g^2 = sum_g (v_i / sigma_i)^2 / r_g ,

and the group's sigmas are scaled by ``s_g`` and the adjustment repeated until every ``s_g``
is within a tolerance of 1 (the fixed point is the best invariant quadratic unbiased estimate,
Koch sec. 3.7.4). Before data snooping has removed the blunders the sums run only over the
components whose normalised residual ``|v_i| / (sigma_i sqrt(r_i))`` is at most the snooping's
critical value ``c`` times ``s_g`` (fixed-point iteration from the robust start
``1.4826 median``), divided by the variance of the standard normal distribution truncated at
``+-c``, ``kappa(c) = 1 - 2 c phi(c) / (2 Phi(c) - 1)`` (Johnson, Kotz & Balakrishnan,
"Continuous univariate distributions", vol. 1, 1994, sec. 13.10.1), so that a clean group is
estimated without bias; and a unit (a point's observations, an image's GNSS position) whose
sum of squares fails a chi-square test is left out as a whole (:func:`group_factor`).

Groups (:data:`GROUPS`): tie measurements, control measurements (the image coordinates of
control and check points), control coordinates, GNSS projection centres, IMU attitudes. A
group with less than ``min_redundancy`` keeps its a priori sigmas (its estimate's relative
standard error ``1 / sqrt(2 r_g)`` would exceed 22 %) unless, once blunders are out, its
residuals prove them too small (:func:`applicable`); so does a group the caller fixes.

Control points tested as a whole: with the point's given coordinates ``l`` (covariance
``S``, weight ``P = S^-1`` on the given components), the adjusted coordinates ``X`` with
cofactor ``Q_X`` (a priori unit variance) come from combining ``l`` with the block's own
intersection ``X_(j)`` (cofactor ``Q_(j)``), so ``Q_(j) = (Q_X^-1 - P)^-1`` and
``X_(j) = Q_(j) (Q_X^-1 X - P l)`` exactly in the linearised model: the intersection from the
block adjusted without the point's coordinates. The test of ``d = l - X_(j)``,

    T = d' (S + Q_(j))^-1 d  ~  chi^2(q)   (q given components),

is the q-dimensional outlier test of the point's coordinate group (Koch 1999, sec. 4.4.4,
``T = v' P C (C' P Q_vv P C)^-1 C' P v`` with ``C`` selecting the group, which is ``d``'s
Mahalanobis norm; Teunissen, "Testing theory", 2000, sec. 4.5), with the critical value the
chi-square quantile of ``alpha`` divided among the tested points. Unlike the one-dimensional
normalised residuals of data snooping it is not masked by a precise coordinate, whose own
redundancy number is small: a point 2 m off with a 2 cm sigma pushes its error into its image
measurements, one of which snooping then rejects, while ``d`` shows the 2 m against the
block's few centimetres.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr
from scipy.stats import chi2

from .._validate import FloatArray, readonly
from ..errors import DegenerateConfiguration, ShapeMismatch
from .problem import BundleProblem, PointRole
from .solver import AdjustmentOptions, BundleResult, adjust
from .statistics import direct_redundancy_numbers, snooping_critical_value

__all__ = [
    "GROUPS",
    "BlockAdjustment",
    "ControlPointTest",
    "GroupResiduals",
    "VarianceComponent",
    "VarianceEstimate",
    "adjust_with_variance_components",
    "control_point_tests",
    "group_factor",
    "iterate_variance_components",
    "truncated_normal_variance",
    "variance_factor",
]

GroupName = Literal[
    "tie_measurements",
    "control_measurements",
    "control_coordinates",
    "gnss_positions",
    "imu_attitudes",
]
#: The observation groups of a bundle block, in report order.
GROUPS: tuple[GroupName, ...] = (
    "tie_measurements",
    "control_measurements",
    "control_coordinates",
    "gnss_positions",
    "imu_attitudes",
)
_UNITS = {
    "tie_measurements": "mm",
    "control_measurements": "mm",
    "control_coordinates": "m",
    "gnss_positions": "m",
    "imu_attitudes": "rad",
}

#: Fewest components with a redundancy number above 1e-6 for a group estimate.
MIN_COMPONENTS = 10
#: Level of the test that a group with little redundancy has too small a priori sigmas.
ALPHA_EXCESS = 0.001
#: Largest change of a group's factor in one run (the first estimate of a group with a
#: redundancy near 0 can be off by orders of magnitude; the iteration then settles).
MAX_STEP = 10.0
#: Most preparatory (non-final) evaluations of :func:`iterate_variance_components`.
MAX_PREPARATORY = 50


def truncated_normal_variance(c: float) -> float:
    """Variance of the standard normal distribution truncated to ``[-c, c]``:
    ``1 - 2 c phi(c) / (2 Phi(c) - 1)`` (module docstring); 1 for ``c`` = inf."""
    if not np.isfinite(c):
        return 1.0
    if c <= 0:
        raise ShapeMismatch(f"c: must be > 0, got {c}")
    phi = np.exp(-0.5 * c * c) / np.sqrt(2.0 * np.pi)
    return float(1.0 - 2.0 * c * phi / (2.0 * ndtr(c) - 1.0))


@dataclass(frozen=True)
class GroupEstimate:
    """One group's estimate from one adjustment.

    ``factor`` is ``s_g`` relative to the sigmas of that adjustment, ``redundancy`` the sum of
    the used components' redundancy numbers, ``count`` the components used.
    """

    factor: float
    redundancy: float
    count: int


def group_factor(
    *,
    whitened: ArrayLike,
    redundancy: ArrayLike,
    trim: float | None = None,
    cluster: ArrayLike | None = None,
    cluster_alpha: float = 0.001,
) -> GroupEstimate | None:
    """The variance factor ``s_g`` of one group (module docstring).

    Parameters
    ----------
    whitened : array
        Residuals over their sigmas ``v_i / sigma_i``, one per observation component.
    redundancy : array
        Their redundancy numbers ``r_i`` (same shape).
    trim : float, optional
        The data snooping's critical value: the sums run over ``|v| / (sigma sqrt(r)) <=
        trim s`` only, with the truncation's consistency factor.
    cluster : array of int, optional
        With ``trim``: the unit each component belongs to (its point, its image). A unit
        whose ``sum (v / sigma)^2 / s^2`` exceeds the chi-square quantile of
        ``1 - cluster_alpha`` with its redundancy ``sum r`` as degrees of freedom is left
        out as a whole: a blunder spreads onto the other observations of its point, a few
        sigma each, which a component-wise trim keeps (and a blunder of a control point
        would then inflate its group's sigma and hide itself).
    cluster_alpha : float
        Level of that test per unit.

    Returns
    -------
    GroupEstimate or None
        None when fewer than :data:`MIN_COMPONENTS` components have ``r > 1e-6``, or the
        residuals are all zero.
    """
    u = np.asarray(whitened, dtype=np.float64).reshape(-1)
    r = np.asarray(redundancy, dtype=np.float64).reshape(-1)
    if u.shape != r.shape:
        raise ShapeMismatch(f"whitened, redundancy: shapes differ ({u.shape} and {r.shape})")
    cl = (
        np.zeros(u.size, dtype=np.int64)
        if cluster is None
        else np.unique(np.asarray(cluster).reshape(-1), return_inverse=True)[1].reshape(-1)
    )
    if cl.shape != u.shape:
        raise ShapeMismatch(f"cluster: expected {u.size} entries, got {cl.size}")
    ok = (r > 1e-6) & np.isfinite(u) & np.isfinite(r)
    if int(ok.sum()) < MIN_COMPONENTS:
        return None
    u, r, cl = u[ok], np.minimum(r[ok], 1.0), cl[ok]
    if not np.any(u):
        return None
    if trim is None:
        return GroupEstimate(float(np.sqrt(np.sum(u**2) / np.sum(r))), float(np.sum(r)), u.size)
    kappa = truncated_normal_variance(trim)
    x = np.abs(u) / np.sqrt(r)
    q_cl = np.bincount(cl, weights=u**2)
    # The units' critical values, with their redundancy as degrees of freedom.
    crit_cl = (
        chi2.ppf(1.0 - cluster_alpha, np.maximum(np.bincount(cl, weights=r), 0.05))
        if cluster is not None
        else None
    )

    def kept(s: float) -> NDArray[np.bool_]:
        keep: NDArray[np.bool_] = x <= trim * s
        if crit_cl is not None:
            keep &= (q_cl / s**2 <= crit_cl)[cl]
        return keep

    s = float(1.4826 * np.median(x))
    if s <= 0:
        s = float(np.sqrt(np.mean(x**2)))
    for _ in range(100):
        keep = kept(s)
        if not keep.any():
            return None
        new = float(np.sqrt(np.sum(u[keep] ** 2) / (kappa * np.sum(r[keep]))))
        if abs(new - s) <= 1e-9 * s:
            s = new
            break
        s = new
    keep = kept(s)
    return GroupEstimate(s, float(np.sum(r[keep])), int(keep.sum()))


def applicable(
    estimate: GroupEstimate | None, *, min_redundancy: float, excess: bool = True
) -> bool:
    """Whether a group's estimate is applied: its redundancy is at least ``min_redundancy``,
    or, with less and ``excess``, its residuals show the a priori sigmas too small beyond
    doubt (``s^2 r_g`` above the chi-square quantile of 0.999 with ``r_g`` degrees of
    freedom: a precise control coordinate whose block disagrees with it by decimetres has a
    redundancy near 0 at its a priori sigma, and a large one at its estimated sigma). Only
    once blunders are out (a blunder of one such coordinate would otherwise widen them all
    and hide itself)."""
    if estimate is None:
        return False
    if estimate.redundancy >= min_redundancy:
        return True
    if not excess:
        return False
    q = estimate.factor**2 * estimate.redundancy
    return bool(q > chi2.ppf(1.0 - ALPHA_EXCESS, max(estimate.redundancy, 1e-3)))


def variance_factor(
    *,
    residuals_mm: ArrayLike,
    sigma_mm: ArrayLike,
    redundancy: ArrayLike,
    trim: float | None = None,
) -> float | None:
    """The variance factor of a group of image observations: :func:`group_factor` of the
    ``(m, 2)`` residuals over their ``(m,)`` (or ``(m, 2)``) sigmas."""
    v = np.asarray(residuals_mm, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(sigma_mm, dtype=np.float64)
    s = s[:, None] if s.ndim == 1 else s
    est = group_factor(whitened=v / s, redundancy=redundancy, trim=trim)
    return None if est is None else est.factor


# ----------------------------------------------------------------------------------------------
# The iteration, for any adjustment.


@dataclass(frozen=True)
class GroupResiduals:
    """One group's residuals over the sigmas of the adjustment that produced them, their
    redundancy numbers (same shape), optionally the unit (point, image) of each component
    (:func:`group_factor`'s ``cluster``) and a trim of this group's own (used when the
    evaluation gives none)."""

    whitened: FloatArray
    redundancy: FloatArray
    cluster: NDArray[np.int64] | None = None
    trim: float | None = None


@dataclass(frozen=True)
class VarianceComponent:
    """A group's row of the report.

    Attributes
    ----------
    group : str
    count : int
        Observation components in the last adjustment (0: the group is empty).
    factor : float or None
        Estimated sigma over a priori sigma: applied, the product of the runs' estimates;
        not applied, the last run's estimate (None: not estimable).
    posterior_factor : float or None
        The last adjustment's ``s_g``: about 1 when the applied factor has settled.
    redundancy : float
        The group's sum of redundancy numbers in the last adjustment.
    redundancy_share : float
        ``redundancy`` over the sum over all groups.
    applied : bool
        Whether the group's sigmas were scaled by ``factor``.
    note : str
        Why a group was not applied (fixed, too little redundancy, empty).
    """

    group: str
    count: int
    factor: float | None
    posterior_factor: float | None
    redundancy: float
    redundancy_share: float
    applied: bool
    note: str


@dataclass(frozen=True)
class VarianceEstimate:
    """The outcome of :func:`iterate_variance_components`.

    ``factors`` are the applied factors per group (1 for groups not applied), ``runs`` the
    adjustments evaluated, ``settled`` whether every applied factor's last update was within
    the tolerance, ``history`` each run's ``s_g`` per group (None: not estimable).
    """

    factors: dict[str, float]
    components: tuple[VarianceComponent, ...]
    runs: int
    settled: bool
    history: tuple[dict[str, float | None], ...]


Evaluate = Callable[
    [Mapping[str, float]],
    tuple[Mapping[str, GroupResiduals], float | None, bool, Mapping[str, float] | None],
]


def iterate_variance_components(
    *,
    evaluate: Evaluate,
    groups: Sequence[str],
    fixed: Collection[str] = (),
    tolerance: float = 0.05,
    max_runs: int = 6,
    min_redundancy: float = 10.0,
) -> VarianceEstimate:
    """Iterated variance component estimation around any adjustment (module docstring).

    Parameters
    ----------
    evaluate : callable
        ``evaluate(factors) -> (residuals, trim, final, used)``: adjust with each group's a
        priori sigmas times ``factors[group]`` and return each group's
        :class:`GroupResiduals`, the critical value to trim at (None: no trimming), whether
        this adjustment may be the last (False for preparatory runs, e.g. before data
        snooping) and the factors it used when it changed them itself (else None).
    groups : sequence of str
        The groups to estimate.
    fixed : collection of str
        Groups whose a priori sigmas are kept (estimated and reported, not applied).
    tolerance : float
        Stop when every applied group's ``|s_g - 1|`` is at most this after a final run.
    max_runs : int
        At most this many final evaluations (preparatory ones do not count, at most
        :data:`MAX_PREPARATORY` of them); the last one's factors are those reported.
    min_redundancy : float
        A group with less redundancy keeps its a priori sigmas.

    Returns
    -------
    VarianceEstimate
    """
    if max_runs < 1:
        raise ShapeMismatch(f"max_runs: must be >= 1, got {max_runs}")
    if not tolerance > 0:
        raise ShapeMismatch(f"tolerance: must be > 0, got {tolerance}")
    factors = {g: 1.0 for g in groups}
    history: list[dict[str, float | None]] = []
    runs = finals = 0
    settled = False
    while True:
        res, trim, final, used = evaluate(dict(factors))
        if used is not None:
            factors.update(used)
        runs += 1
        finals += int(final)
        if runs - finals > MAX_PREPARATORY:
            raise ShapeMismatch(f"evaluate: no final adjustment in {runs} evaluations")
        est: dict[str, GroupEstimate | None] = {}
        for g in groups:
            gr = res.get(g)
            est[g] = (
                None
                if gr is None
                else group_factor(
                    whitened=gr.whitened,
                    redundancy=gr.redundancy,
                    trim=trim if trim is not None else gr.trim,
                    cluster=gr.cluster,
                )
            )
        history.append({g: None if e is None else e.factor for g, e in est.items()})
        apply = [
            g
            for g in groups
            if g not in fixed and applicable(est[g], min_redundancy=min_redundancy, excess=final)
        ]
        settled = all(abs(est[g].factor - 1.0) <= tolerance for g in apply)  # type: ignore[union-attr]
        if final and (settled or finals >= max_runs):
            break
        for g in apply:
            factors[g] *= float(np.clip(est[g].factor, 1 / MAX_STEP, MAX_STEP))  # type: ignore[union-attr]
    total = sum(float(np.sum(np.clip(res[g].redundancy, 0.0, 1.0))) for g in groups if g in res)
    rows = []
    for g in groups:
        e = est[g]
        gr = res.get(g)
        count = 0 if gr is None else int(np.asarray(gr.whitened).size)
        red = 0.0 if gr is None else float(np.sum(np.clip(gr.redundancy, 0.0, 1.0)))
        applied = factors[g] != 1.0 or (
            g not in fixed and applicable(e, min_redundancy=min_redundancy)
        )
        if count == 0:
            note = "no observations"
        elif g in fixed:
            note = "sigma fixed by the user: estimated, not applied"
        elif e is None:
            note = "not estimable (fewer than 10 components with redundancy)"
        elif not applied:
            note = (
                f"too little redundancy ({red:.1f} < {min_redundancy:g}): a priori sigma kept, "
                "estimate not applied"
            )
        elif not settled:
            note = f"applied; did not settle within {tolerance:.0%} in {finals} adjustments"
        else:
            note = "estimated and applied"
        if applied:
            factor: float | None = factors[g]
        else:
            factor = None if e is None else e.factor
        rows.append(
            VarianceComponent(
                group=g,
                count=count,
                factor=factor,
                posterior_factor=None if e is None else e.factor,
                redundancy=red,
                redundancy_share=red / total if total > 0 else 0.0,
                applied=applied,
                note=note,
            )
        )
    return VarianceEstimate(
        factors={g: factors[g] for g in groups},
        components=tuple(rows),
        runs=runs,
        settled=settled,
        history=tuple(history),
    )


# ----------------------------------------------------------------------------------------------
# Control points tested as a whole.


@dataclass(frozen=True)
class ControlPointTest:
    """The test of one control point's given coordinates against the block (module
    docstring).

    Attributes
    ----------
    point : int
        Index of the point (into the caller's arrays).
    name : str
    testable : bool
        False when the point's rays alone do not determine it (e.g. measured in one image).
    intersected : (3,)
        ``X_(j)``, the point from the block without its given coordinates (m).
    difference : (3,)
        ``l - X_(j)`` of the given components (NaN where not given).
    sigma_difference : (3,)
        Its predicted standard deviations ``sqrt(diag(S + Q_(j)))`` (NaN where not given).
    statistic, critical_value : float
        ``T`` and the chi-square quantile it is compared with.
    dof : int
        Number of given components.
    failed : bool
        ``T > critical_value``.
    """

    point: int
    name: str
    testable: bool
    intersected: FloatArray
    difference: FloatArray
    sigma_difference: FloatArray
    statistic: float
    critical_value: float
    dof: int
    failed: bool

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: point (its name), testable, difference_m and sigma_difference_m
        (``{X, Y, Z}``, None where not given), statistic, critical_value, components,
        failed."""

        def vec(v: FloatArray) -> dict[str, float | None]:
            return {c: (float(v[a]) if np.isfinite(v[a]) else None) for a, c in enumerate("XYZ")}

        return {
            "point": self.name,
            "testable": self.testable,
            "difference_m": vec(self.difference),
            "sigma_difference_m": vec(self.sigma_difference),
            "statistic": self.statistic,
            "critical_value": self.critical_value,
            "components": self.dof,
            "failed": self.failed,
        }


def _inv3(A: FloatArray) -> FloatArray:
    """Inverses of ``(n, 3, 3)`` matrices by cofactors (inf/NaN where singular)."""
    # Columns of the adjugate: cross products of the rows (A adj(A) = det(A) I).
    c = np.stack(
        [
            np.cross(A[:, 1], A[:, 2]),
            np.cross(A[:, 2], A[:, 0]),
            np.cross(A[:, 0], A[:, 1]),
        ],
        axis=2,
    )
    det = np.einsum("ni,ni->n", A[:, 0], c[:, :, 0])
    out: FloatArray = c / det[:, None, None]
    return out


def control_point_tests(
    *,
    given_xyz: ArrayLike,
    sigma_m: ArrayLike,
    adjusted_xyz: ArrayLike,
    cofactor: ArrayLike,
    alpha: float = 0.001,
    names: Sequence[str] | None = None,
    points: ArrayLike | None = None,
    included: bool = True,
    n_tests: int | None = None,
) -> tuple[ControlPointTest, ...]:
    """Each control point's given coordinates against its intersection from the block
    adjusted without them (module docstring), from one adjustment that used them (or, with
    ``included=False``, from the adjustment without them: the leave-one-out itself).

    Parameters
    ----------
    given_xyz, sigma_m : (q, 3)
        Given coordinates and their standard deviations (``inf`` where not given).
    adjusted_xyz : (q, 3)
        The points' adjusted coordinates.
    cofactor : (q, 3, 3)
        Their covariance at a priori unit variance (the adjustment's covariance over its
        ``sigma0^2``).
    alpha : float
        Family-wise significance level, divided among the testable points (Bonferroni).
    names : sequence of str, optional
    points : (q,) int, optional
        Indices reported in :attr:`ControlPointTest.point` (default ``0..q-1``).
    included : bool
        Whether the adjustment used the given coordinates. False: ``adjusted_xyz`` and
        ``cofactor`` already are ``X_(j)`` and ``Q_(j)`` (the points were tie points).
    n_tests : int, optional
        Number of points ``alpha`` is divided among (default: the testable ones given).

    Returns
    -------
    tuple of ControlPointTest
    """
    g = np.asarray(given_xyz, dtype=np.float64).reshape(-1, 3)
    q = g.shape[0]
    s = np.asarray(sigma_m, dtype=np.float64).reshape(q, 3)
    X = np.asarray(adjusted_xyz, dtype=np.float64).reshape(q, 3)
    Q = np.asarray(cofactor, dtype=np.float64).reshape(q, 3, 3)
    if not 0.0 < alpha < 1.0:
        raise ShapeMismatch(f"alpha: must be in (0, 1), got {alpha}")
    nm = list(names) if names is not None else [f"#{j}" for j in range(q)]
    idx = np.arange(q) if points is None else np.asarray(points, dtype=np.int64).reshape(q)
    if len(nm) != q:
        raise ShapeMismatch(f"names: expected {q}, got {len(nm)}")
    given = np.isfinite(s)
    P = np.zeros((q, 3, 3))
    P[:, [0, 1, 2], [0, 1, 2]] = np.where(given, 1.0 / np.where(given, s, 1.0) ** 2, 0.0)
    ok: NDArray[np.bool_] = np.asarray(given.any(axis=1) & np.isfinite(Q).all(axis=(1, 2)))
    Qj = np.where(ok[:, None, None], Q, np.eye(3))
    Xj = np.where(ok[:, None], X, 0.0)
    if included:
        # Q_(j) = (Q_X^-1 - P)^-1, X_(j) = Q_(j) (Q_X^-1 X - P l), per point.
        with np.errstate(all="ignore"):
            Qi = _inv3(Qj)
            Qj = _inv3(Qi - P)
            rhs = np.einsum("nij,nj->ni", Qi, Xj) - np.einsum(
                "nij,nj->ni", P, np.where(given, g, 0.0)
            )
            Xj = np.einsum("nij,nj->ni", Qj, rhs)
    # The rays alone must determine the point: Q_(j) finite and positive definite.
    ok = ok & np.isfinite(Qj).all(axis=(1, 2)) & np.isfinite(Xj).all(axis=1)
    sym = np.where(ok[:, None, None], 0.5 * (Qj + Qj.transpose(0, 2, 1)), np.eye(3))
    ok = ok & (np.linalg.eigvalsh(sym).min(axis=1) > 0)
    Qj = np.where(ok[:, None, None], Qj, np.nan)
    Xj = np.where(ok[:, None], Xj, np.nan)
    n_test = int(ok.sum()) if n_tests is None else int(n_tests)
    out = []
    for j in range(q):
        dof = int(given[j].sum())
        d = np.full(3, np.nan)
        sd = np.full(3, np.nan)
        stat = 0.0
        crit = float(chi2.ppf(1.0 - alpha / max(n_test, 1), max(dof, 1)))
        if ok[j]:
            sel = np.flatnonzero(given[j])
            C = np.diag(s[j, sel] ** 2) + Qj[j][np.ix_(sel, sel)]
            dd = g[j, sel] - Xj[j, sel]
            stat = float(dd @ np.linalg.solve(C, dd))
            d[sel] = dd
            sd[sel] = np.sqrt(np.diag(C))
        out.append(
            ControlPointTest(
                point=int(idx[j]),
                name=nm[j],
                testable=bool(ok[j]),
                intersected=readonly(Xj[j]),
                difference=readonly(d),
                sigma_difference=readonly(sd),
                statistic=stat,
                critical_value=crit,
                dof=dof,
                failed=bool(ok[j] and stat > crit),
            )
        )
    return tuple(out)


def component_failures(
    t: ControlPointTest, *, n_tests: int, alpha: float = 0.001
) -> NDArray[np.bool_]:
    """The given components of a failed control point that fail on their own.

    Each component's difference from the block without the point, over its predicted
    standard deviation, ``|d_a| / sigma_a``, is standard normal when that component is right
    (the marginal of the point's test: Förstner & Wrobel, "Photogrammetric computer vision",
    2016, sec. 4.6, one-dimensional tests); two-sided at ``alpha`` divided among the
    ``n_tests`` points' given components (Bonferroni), never below 3.29 (Baarda's
    ``alpha_0 = 0.001``): :func:`.statistics.snooping_critical_value`. A point 2 m off in
    easting only keeps its northing and height.
    """
    given = np.isfinite(t.difference) & np.isfinite(t.sigma_difference)
    crit = snooping_critical_value(n_tests=max(int(n_tests), 1) * max(t.dof, 1), alpha=alpha)
    z = np.where(given, np.abs(t.difference) / np.where(given, t.sigma_difference, 1.0), 0.0)
    out: NDArray[np.bool_] = given & (z > crit)
    return out


# ----------------------------------------------------------------------------------------------
# The bundle block with its variance components and control tests.


@dataclass(frozen=True)
class BlockAdjustment:
    """The outcome of :func:`adjust_with_variance_components`.

    Attributes
    ----------
    result : BundleResult
        The last adjustment.
    problem : BundleProblem
        The problem of that adjustment: sigmas scaled by the applied factors, failed control
        points turned into tie points.
    initial_problem : BundleProblem
        The problem as given (a priori sigmas).
    control_measurement : (m,) bool
        The observations of the control measurements group.
    variance : VarianceEstimate
    control_tests : tuple of ControlPointTest
        The tests of the last test round (every control point then in the block), and of
        the points turned into tie points or left partly out, from the round that failed
        them.
    demoted : tuple of str
        Control points turned into tie points, in order.
    partial_control : dict of str to str
        Control points of which only the failing components were left out (each failing
        on its own, the others passing), with those components (e.g. ``"X"``); they stay
        control with the rest.
    runs : int
        Bundle adjustments run (each warm-started from the one before).
    warnings : tuple of str
        The last adjustment's warnings, then the control tests' and the estimation's.
    """

    result: BundleResult
    problem: BundleProblem
    initial_problem: BundleProblem
    control_measurement: NDArray[np.bool_]
    variance: VarianceEstimate
    control_tests: tuple[ControlPointTest, ...]
    demoted: tuple[str, ...]
    runs: int
    warnings: tuple[str, ...]
    partial_control: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def summary(self) -> list[dict[str, object]]:
        """One JSON-ready row per group: group, unit, apriori_sigma (the group's median;
        px for image measurements, with apriori_sigma_um, m for coordinates and GNSS, rad
        for IMU), sigma (estimated: factor times apriori_sigma), factor,
        posterior_factor, observations, redundancy, redundancy_share, applied, note."""
        p0, cm = self.initial_problem, self.control_measurement
        ctrl = p0.point_role == PointRole.CONTROL
        sig = p0.control_sigma_m[ctrl]
        sources: dict[str, tuple[FloatArray, str]] = {
            "control_coordinates": (sig[np.isfinite(sig)], "m"),
            "gnss_positions": (p0.gnss_sigma_m.ravel(), "m"),
            "imu_attitudes": (p0.imu_sigma_rad.ravel(), "rad"),
        }
        rows: list[dict[str, object]] = []
        for c in self.variance.components:
            extra: dict[str, object] = {}
            if c.group in ("tie_measurements", "control_measurements"):
                sel = cm if c.group == "control_measurements" else ~cm
                mm = p0.obs_sigma_mm[sel, 0]
                values, unit = mm / p0.obs_mm_per_px[sel], "px"
                extra["apriori_sigma_um"] = float(np.median(mm)) * 1000 if mm.size else None
            else:
                values, unit = sources[c.group]
            apriori = float(np.median(values)) if values.size else None
            rows.append(
                {
                    "group": c.group,
                    "unit": unit,
                    "apriori_sigma": apriori,
                    **extra,
                    "sigma": None if apriori is None or c.factor is None else apriori * c.factor,
                    "factor": c.factor,
                    "posterior_factor": c.posterior_factor,
                    "observations": c.count,
                    "redundancy": c.redundancy,
                    "redundancy_share": c.redundancy_share,
                    "applied": c.applied,
                    "note": c.note,
                }
            )
        return rows


def _wrap(a: FloatArray) -> FloatArray:
    out: FloatArray = (a + np.pi) % (2 * np.pi) - np.pi
    return out


def _direct_redundancy(cov: FloatArray, sigma0: float, sig: FloatArray) -> FloatArray:
    """Redundancy numbers of direct observations of parameters with covariance
    ``cov = sigma0^2 Q`` (:func:`.statistics.direct_redundancy_numbers`)."""
    return direct_redundancy_numbers(np.diagonal(cov, axis1=-2, axis2=-1) / sigma0**2, sig)


def _group_residuals(
    problem: BundleProblem, result: BundleResult, control_measurement: NDArray[np.bool_]
) -> dict[str, GroupResiduals]:
    """Each group's whitened residuals, redundancy numbers and units (points, images)."""
    out: dict[str, GroupResiduals] = {}
    used = result.used
    for name, mask in (
        ("tie_measurements", used & ~control_measurement),
        ("control_measurements", used & control_measurement),
    ):
        out[name] = GroupResiduals(
            whitened=readonly(result.residuals_mm[mask] / problem.obs_sigma_mm[mask]),
            redundancy=readonly(np.asarray(result.redundancy_numbers[mask])),
            cluster=np.repeat(problem.obs_point[mask], 2),
        )
    s0 = result.sigma0
    ce, cp = result.covariance_exterior, result.covariance_points
    if s0 <= 0 or ce is None or cp is None:
        return out
    rejected = {r.point for r in result.rejections if r.kind == "control"}
    kept = np.array([name not in rejected for name in problem.point_names], dtype=bool)
    ctrl = np.flatnonzero(
        (problem.point_role == PointRole.CONTROL)
        & np.isfinite(problem.control_sigma_m).any(axis=1)
        & kept
    )
    sig = problem.control_sigma_m[ctrl]
    fin = np.isfinite(sig)
    v = (result.points[ctrl] - problem.control_xyz[ctrl]) / np.where(fin, sig, 1.0)
    out["control_coordinates"] = GroupResiduals(
        whitened=readonly(v[fin]),
        redundancy=readonly(_direct_redundancy(cp[ctrl], s0, sig)[fin]),
        cluster=np.repeat(ctrl, 3).reshape(-1, 3)[fin],
    )
    gi, ai = problem.gnss_image, problem.imu_image
    dg = (result.position[gi] - problem.gnss_xyz) / problem.gnss_sigma_m
    da = _wrap(result.angles[ai] - problem.imu_angles) / problem.imu_sigma_rad
    out["gnss_positions"] = GroupResiduals(
        whitened=readonly(dg.ravel()),
        redundancy=readonly(_direct_redundancy(ce[gi, :3, :3], s0, problem.gnss_sigma_m).ravel()),
        cluster=np.repeat(gi, 3),
    )
    out["imu_attitudes"] = GroupResiduals(
        whitened=readonly(da.ravel()),
        redundancy=readonly(_direct_redundancy(ce[ai, 3:, 3:], s0, problem.imu_sigma_rad).ravel()),
        cluster=np.repeat(ai, 3),
    )
    return out


def _scaled(
    base: BundleProblem,
    factors: Mapping[str, float],
    control_measurement: NDArray[np.bool_],
    role: NDArray[np.int64],
    warm: BundleResult | None,
    left_out: NDArray[np.bool_] | None = None,
) -> BundleProblem:
    fo = np.where(
        control_measurement,
        factors.get("control_measurements", 1.0),
        factors.get("tie_measurements", 1.0),
    )
    csig = np.where((role == PointRole.CONTROL)[:, None], base.control_sigma_m, np.inf)
    if left_out is not None:
        csig = np.where(left_out, np.inf, csig)
    changes: dict[str, object] = {
        "obs_sigma_mm": readonly(base.obs_sigma_mm * fo[:, None]),
        "point_role": role,
        "control_sigma_m": readonly(csig * factors.get("control_coordinates", 1.0)),
        "gnss_sigma_m": readonly(base.gnss_sigma_m * factors.get("gnss_positions", 1.0)),
        "imu_sigma_rad": readonly(base.imu_sigma_rad * factors.get("imu_attitudes", 1.0)),
    }
    if warm is not None:
        changes.update(position=warm.position, angles=warm.angles, points=warm.points)
        if warm.calibration is not None:  # the self-calibration too
            changes["calibration_start"] = warm.calibration
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def adjust_with_variance_components(
    problem: BundleProblem,
    options: AdjustmentOptions | None = None,
    *,
    control_measurement: ArrayLike | None = None,
    fixed_groups: Collection[str] = (),
    test_control: bool = True,
    tolerance: float = 0.05,
    max_runs: int = 3,
    min_redundancy: float = 10.0,
) -> BlockAdjustment:
    """Adjust a block with its variance components estimated and its control tested.

    The sequence, each adjustment warm-started from the one before:

    1. with the a priori sigmas and no rejections: every group's trimmed factor (module
       docstring), applied (skipped when every group is fixed);
    2. with those sigmas and no rejections: each control point tested as a whole
       (:func:`control_point_tests`); the one that fails worst is turned into a tie point
       (its image measurements stay) and the block adjusted again, until none fails, at most
       fewer than half of the tested points (more failures point at the control's stated
       sigmas or its CRS, said so), never one that the datum needs; the factors again. A
       blunder widens the control measurements' factor and so hides itself: a point that
       would fail with that factor at most 1 is tested again in the block adjusted without
       it (with that block's factors) and turned into a tie point when it fails there;
    3. with data snooping (``options``): the factors of the observations it kept (the tie
       measurements' untrimmed: so that sigma0 comes out near 1), repeated until all are
       within ``tolerance`` of 1 (at most ``max_runs`` adjustments of this
       step).

    Parameters
    ----------
    problem : BundleProblem
        With a priori sigmas.
    options : AdjustmentOptions, optional
        Of the adjustments (in steps 1 and 2 without rejections).
    control_measurement : (m,) bool, optional
        Observations that belong to the control measurements group (default: those of
        control and check points); the others are tie measurements.
    fixed_groups : collection of str
        Groups of :data:`GROUPS` whose sigmas are kept.
    test_control : bool
        Step 2 (only with ``options.blunder_detection``).
    tolerance, max_runs, min_redundancy
        As :func:`iterate_variance_components`.

    Returns
    -------
    BlockAdjustment

    Raises
    ------
    ShapeMismatch
        An unknown group or a mask of the wrong length.
    TooFewPoints, DegenerateConfiguration, NoConvergence
        From :func:`.solver.adjust`.
    """
    o = options or AdjustmentOptions()
    unknown = sorted(set(fixed_groups) - set(GROUPS))
    if unknown:
        raise ShapeMismatch(
            f"fixed_groups: unknown group(s) {', '.join(map(repr, unknown))} (expected "
            f"{', '.join(GROUPS)})"
        )
    m = problem.n_observations
    if control_measurement is None:
        cm = problem.point_role[problem.obs_point] != PointRole.TIE
    else:
        cm = np.asarray(control_measurement, dtype=bool).reshape(-1)
        if cm.shape != (m,):
            raise ShapeMismatch(f"control_measurement: expected {m} entries, got {cm.size}")
    snoop = o.blunder_detection
    # Preparatory runs: statistics (redundancy numbers, covariances) but no rejections.
    quiet = dataclasses.replace(
        o, blunder_detection=True, max_rejections=0, compute_covariance=True
    )
    final_opts = (
        dataclasses.replace(o, compute_covariance=True)
        if snoop
        else dataclasses.replace(quiet, alpha=o.alpha)
    )
    role = np.array(problem.point_role)
    everything_fixed = set(GROUPS) <= set(fixed_groups)
    has_control = bool(np.isfinite(problem.control_sigma_m[role == PointRole.CONTROL]).any())
    stage = [2 if everything_fixed else 1]
    state: dict[str, object] = {"warm": None, "runs": 0}
    tests: list[ControlPointTest] = []
    failed_tests: list[ControlPointTest] = []
    demoted: list[str] = []
    notes: list[str] = []
    tested_once = [False]
    # Components of control points left out because they alone failed (demote()).
    left_out = np.zeros((problem.n_points, 3), dtype=bool)
    partial: dict[str, str] = {}

    def run(factors: Mapping[str, float], opts: AdjustmentOptions) -> BundleResult:
        warm = state["warm"]
        prob = _scaled(problem, factors, cm, role, warm, left_out)  # type: ignore[arg-type]
        res = adjust(prob, opts)
        state["warm"], state["prob"] = res, prob
        state["runs"] = int(state["runs"]) + 1  # type: ignore[call-overload]
        return res

    def trim_of(res: BundleResult, prob: BundleProblem) -> float:
        n = 2 * int(res.used.sum()) + int(
            np.isfinite(prob.control_sigma_m[prob.point_role == PointRole.CONTROL]).sum()
        )
        return snooping_critical_value(n_tests=n, alpha=o.alpha, critical_value=o.critical_value)

    def refit(res: BundleResult, factors: Mapping[str, float]) -> dict[str, float]:
        """One step of the factors from ``res`` (as :func:`iterate_variance_components`)."""
        prob: BundleProblem = state["prob"]  # type: ignore[assignment]
        out = dict(factors)
        trim = trim_of(res, prob)
        for g, gr in _group_residuals(prob, res, cm).items():
            e = group_factor(
                whitened=gr.whitened, redundancy=gr.redundancy, trim=trim, cluster=gr.cluster
            )
            if g not in fixed_groups and applicable(e, min_redundancy=min_redundancy, excess=False):
                assert e is not None
                out[g] = out[g] * float(np.clip(e.factor, 1 / MAX_STEP, MAX_STEP))
        return out

    def demote(t: ControlPointTest, n_tests: int) -> bool:
        """Take a failed point's control out: only its failing components when the others
        pass on their own (True: the point stays control with those), else all of it (a tie
        point)."""
        failed_tests[:] = [x for x in failed_tests if x.name != t.name] + [t]
        d = ", ".join(
            f"d{c} {t.difference[a]:+.3f} m (sigma {t.sigma_difference[a]:.3f})"
            for a, c in enumerate("XYZ")
            if np.isfinite(t.difference[a])
        )
        head = (
            f"control point '{t.name}' does not fit the block: given minus its intersection "
            f"from the block without it {d}; chi-square {t.statistic:.1f} > "
            f"{t.critical_value:.1f} ({t.dof} components)"
        )
        bad = component_failures(t, n_tests=n_tests, alpha=o.alpha)
        given = np.isfinite(t.difference)
        if t.name not in partial and bad.any() and (given & ~bad).any():
            left_out[t.point] |= bad
            role[t.point] = PointRole.CONTROL
            out = "".join(c for a, c in enumerate("XYZ") if bad[a])
            kept = "".join(c for a, c in enumerate("XYZ") if given[a] and not bad[a])
            partial[t.name] = out
            notes.append(
                f"{head}: its {out} left out (each failing on its own), {kept} kept as control"
            )
            return True
        role[t.point] = PointRole.TIE
        left_out[t.point] = False
        partial.pop(t.name, None)
        demoted.append(t.name)
        notes.append(f"{head}: used as a tie point, its image measurements kept")
        return False

    def control_round(factors: Mapping[str, float]) -> tuple[BundleResult, dict[str, float]]:
        """Step 2 (docstring): test, turn the worst failing point into a tie point, again."""
        f = dict(factors)
        res = run(f, quiet)
        n_tested: int | None = None
        while True:
            prob: BundleProblem = state["prob"]  # type: ignore[assignment]
            ctrl = np.flatnonzero(
                (role == PointRole.CONTROL) & np.isfinite(prob.control_sigma_m).any(axis=1)
            )
            if res.covariance_points is None or res.sigma0 <= 0 or not ctrl.size:
                return res, f
            cur = control_point_tests(
                given_xyz=prob.control_xyz[ctrl],
                sigma_m=prob.control_sigma_m[ctrl],
                adjusted_xyz=res.points[ctrl],
                cofactor=res.covariance_points[ctrl] / res.sigma0**2,
                alpha=o.alpha,
                names=[prob.point_names[j] for j in ctrl],
                points=ctrl,
                n_tests=n_tested,
            )
            tests[:] = list(cur)
            if n_tested is None:
                n_tested = sum(t.testable for t in cur)
            # A blunder inflates the control measurements' factor and so hides itself: a
            # point that would fail with that factor at most 1 is a candidate, tested in the
            # block adjusted without it, with the factors of that block.
            inflation = max(f.get("control_measurements", 1.0), 1.0) ** 2
            cand = sorted(
                (t for t in cur if t.statistic * inflation > t.critical_value),
                key=lambda t: -t.statistic * inflation / t.critical_value,
            )
            if not cand:
                return res, f
            worst = cand[0]
            if len(demoted) + len(partial) + 1 > (n_tested - 1) // 2:
                if any(t.failed for t in cand):
                    names = ", ".join(f"'{t.name}'" for t in cand if t.failed)
                    notes.append(
                        f"control points {names} fail the control point test but are kept: "
                        f"{len(demoted) + len(partial)} of {n_tested} already turned into tie "
                        "points or left partly out, and "
                        "more failures point at the control's stated sigmas (or its CRS), "
                        "not at single points"
                    )
                return res, f
            saved = (res, state["warm"], state["prob"], f)
            role[worst.point] = PointRole.TIE
            try:
                res = run(f, quiet)
                if not worst.failed:
                    f = refit(res, f)
                    res = run(f, quiet)
            except DegenerateConfiguration:
                role[worst.point] = PointRole.CONTROL
                res, state["warm"], state["prob"], f = saved
                if worst.failed:
                    notes.append(
                        f"control point '{worst.name}' fails the control point test "
                        f"(chi-square {worst.statistic:.1f} > {worst.critical_value:.1f}) but "
                        "the datum needs it: kept"
                    )
                return res, f
            if worst.failed:
                if demote(worst, n_tested):
                    res = run(f, quiet)
                continue
            j = worst.point
            cov = res.covariance_points
            direct = control_point_tests(
                given_xyz=problem.control_xyz[j],
                # a component already left out (demote()) is not tested again
                sigma_m=np.where(left_out[j], np.inf, problem.control_sigma_m[j])
                * f.get("control_coordinates", 1.0),
                adjusted_xyz=res.points[j],
                cofactor=(np.full((3, 3), np.nan) if cov is None else cov[j]) / res.sigma0**2,
                alpha=o.alpha,
                names=[worst.name],
                points=[j],
                included=False,
                n_tests=n_tested,
            )[0]
            if direct.failed:
                if demote(direct, n_tested):
                    res = run(f, quiet)
                continue
            role[j] = PointRole.CONTROL
            res, state["warm"], state["prob"], f = saved
            return res, f

    def evaluate(
        factors: Mapping[str, float],
    ) -> tuple[Mapping[str, GroupResiduals], float | None, bool, Mapping[str, float] | None]:
        used: dict[str, float] | None = None
        if stage[0] == 1:
            res = run(factors, quiet)
            stage[0] = 2
            final = False
        elif stage[0] == 2 and test_control and snoop and has_control and not tested_once[0]:
            tested_once[0] = True
            res, used = control_round(factors)
            final = False
        else:
            res = run(factors, final_opts)
            final = True
        prob: BundleProblem = state["prob"]  # type: ignore[assignment]
        # After data snooping the tie measurements' plain estimate over what it kept (the a
        # posteriori sigma0 then comes out near 1 even with heavy tails below the critical
        # value); the small groups' stay trimmed (a blunder of a control point that
        # snooping did not see would otherwise inflate them and hide itself); before
        # snooping all trimmed.
        trim = trim_of(res, prob)
        groups = _group_residuals(prob, res, cm)
        if final and snoop:
            groups = {
                g: gr if g == "tie_measurements" else dataclasses.replace(gr, trim=trim)
                for g, gr in groups.items()
            }
            return groups, None, final, used
        return groups, trim, final, used

    est = iterate_variance_components(
        evaluate=evaluate,
        groups=GROUPS,
        fixed=fixed_groups,
        tolerance=tolerance,
        max_runs=max_runs,
        min_redundancy=min_redundancy,
    )
    result: BundleResult = state["warm"]  # type: ignore[assignment]
    final_problem: BundleProblem = state["prob"]  # type: ignore[assignment]
    if not est.settled:
        notes.append(
            f"variance components: not settled within {tolerance:.0%} after {est.runs} "
            "adjustments; the last factors are applied and reported"
        )
    skipped = [
        c.group for c in est.components if c.count and not c.applied and c.group not in fixed_groups
    ]
    if skipped:
        notes.append(
            "variance components: too little redundancy to estimate "
            + ", ".join(g.replace("_", " ") for g in skipped)
            + ": their a priori sigmas are kept"
        )
    # A point left partly out is reported by the test that failed it (its re-test with the
    # components kept passed, or it would have become a tie point).
    failed_by_name = {t.name: t for t in failed_tests}
    last = tuple(failed_by_name.get(t.name, t) if t.name in partial else t for t in tests)
    in_last = {t.name for t in last}
    all_tests = last + tuple(t for t in failed_tests if t.name not in in_last)
    return BlockAdjustment(
        result=result,
        problem=final_problem,
        initial_problem=problem,
        control_measurement=cm,
        variance=est,
        control_tests=all_tests,
        demoted=tuple(demoted),
        partial_control=dict(partial),
        runs=int(state["runs"]),  # type: ignore[call-overload]
        warnings=tuple(result.warnings) + tuple(notes),
    )
