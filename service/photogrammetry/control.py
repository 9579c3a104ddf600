"""Absolute orientation from control as surveyors have it: robust similarity and datum check.

Control points come with any mix of components (full ``xyz``, planimetric ``xy``, height
``z``) and with their own standard deviations, from millimetres (a total station) to metres
(a handheld GPS). Two functions build on :func:`.similarity3d.fit_similarity3d`:

- :func:`fit_similarity_robust`: the 7-parameter similarity from a closed-form start
  (Umeyama on the full points, or the plane similarity of the planimetric points with the
  heights for the vertical, after turning the model's ``up`` vertical: any model orientation),
  Gauss-Newton, then leave-one-out testing of every point: its given coordinates against
  its prediction from the others, with the covariance ``C = Sigma_given + s^2 R Sigma_model
  R^T + J Q_others J^T`` (the stated sigma, the model point's own precision and the
  prediction's propagated precision), ``T = v' C^-1 v`` chi-square with as many degrees of
  freedom as the point has given components (Baarda's data snooping applied to points,
  Foerstner & Wrobel, "Photogrammetric Computer Vision", 2016, sec. 4.6; Koch, "Parameter
  estimation and hypothesis testing in linear models", sec. 4.4). The point with the
  smallest p-value below ``alpha`` is excluded and the test repeated. No fixed distance.
- :func:`assess_datum`: the fit's cofactor matrix (a-priori covariance of the parameters
  from the stated sigmas) turned into the datum's weak directions: the eigenvectors of the
  rotation block (small rotations about the target axes), each with its sigma and its effect
  at the block's extent, named as the rotation about the line on which the control lies, a
  tilt when heights are few, the rotation about the vertical or the scale when the control
  covers one corner (Foerstner & Wrobel, sec. 4.5, "datum and gauge"; Kraus,
  "Photogrammetry", vol. 2, sec. 4.5 on control distribution).
:func:`control_geometry_defect` names a datum that control cannot fix at all;
:func:`datum_verdict` is the service's one datum rule (enough control, or else GNSS);
:func:`place_by_control` puts a model into the target frame by its control (the robust
similarity with the missing heights from the model, then the datum judged).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from ._validate import FloatArray, as_float_array, as_points, readonly, same_length
from .errors import DegenerateConfiguration, NoConvergence, ShapeMismatch, TooFewPoints
from .rotation import skew
from .similarity3d import Similarity3DFit, fit_similarity3d

__all__ = [
    "MIN_CONTROL_POINTS",
    "MIN_GNSS_POSITIONS",
    "DatumAssessment",
    "DatumVerdict",
    "Placement",
    "RobustSimilarity",
    "WeakDirection",
    "assess_datum",
    "control_geometry_defect",
    "datum_verdict",
    "fit_similarity_robust",
    "place_by_control",
]

BoolArray = NDArray[np.bool_]


def _sigmas(name: str, value: ArrayLike, n: int) -> FloatArray:
    """Per-coordinate standard deviations ``(n, 3)``; ``inf`` marks a coordinate not given."""
    a = np.asarray(value, dtype=np.float64)
    if a.shape == (n,) or a.shape == ():
        a = np.broadcast_to(a.reshape(-1, 1) if a.ndim else a, (n, 3))
    if a.shape != (n, 3):
        raise ShapeMismatch(f"{name}: expected shape ({n},) or ({n}, 3), got {a.shape}")
    if np.any(np.isnan(a)) or np.any(a < 0):
        raise ShapeMismatch(f"{name}: standard deviations must be >= 0 (inf: not given)")
    return np.array(a, dtype=np.float64)


def control_geometry_defect(*, target: ArrayLike, target_sigma: ArrayLike) -> str | None:
    """Why control with these components cannot fix a 7-parameter datum, or None.

    ``target`` (n, 3) may hold NaN where ``target_sigma`` is ``inf`` (the component is not
    given). The checks are counts and spans only: heights at no point (vertical shift and
    tilt free), fewer than 2 planimetric points (rotation about the vertical and scale
    free), heights at fewer than 3 points or only on one line together with planimetric
    points all on that line (the tilt about it free).
    """
    sig = _sigmas("target_sigma", target_sigma, np.shape(target)[0])
    xt = np.asarray(target, dtype=np.float64)
    plan = np.all(np.isfinite(sig[:, :2]), axis=1)
    height = np.isfinite(sig[:, 2])
    if not height.any():
        return (
            "no control point has a height (components 'xy' only): the vertical shift and "
            "the tilt of the block are undetermined; give the heights of at least 3 points "
            "not on one line (components 'xyz' or 'z'), or GNSS positions of the images"
        )
    if plan.sum() < 2:
        free = "the plan position, " if not plan.any() else ""
        return (
            f"{int(plan.sum())} control point(s) with planimetric coordinates: {free}the "
            "rotation about the vertical and the scale are undetermined; at least 2 are needed "
            "(3 or more, spread over the block, for a check)"
        )

    # Every point with a plan position (a height point's X, Y are its approximate position).
    used = (plan | height) & np.all(np.isfinite(xt[:, :2]), axis=1)
    xy = xt[used, :2]
    sv = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False) if xy.shape[0] >= 2 else None
    if sv is None or sv.size < 2 or not sv[1] > 1e-6 * max(float(sv[0]), 1e-12):
        return (
            "all control points lie on one line in plan: the rotation about that line "
            "is undetermined; add control points off the line"
        )
    return None


@dataclass(frozen=True)
class RobustSimilarity:
    """A similarity fitted robustly to control points (:func:`fit_similarity_robust`).

    Attributes
    ----------
    fit : Similarity3DFit
        The fit on the kept points with the combined weights ``1 / (sigma_given^2 +
        s^2 sigma_model^2)``.
    kept : (n,) bool
    excluded : tuple of int
        Points excluded, in the order they were found.
    statistic : (n,)
        Each point's leave-one-out statistic ``v' C^-1 v`` against the final fit of the
        others (NaN where the others do not fix the datum without it).
    dof : (n,) int
        Its degrees of freedom (the point's given components).
    p_value : (n,)
    residual : (n, 3)
        Given minus predicted from the others (target units; NaN for a component not
        given or not testable).
    sigma_residual : (n, 3)
        Standard deviation of that residual (the diagonal of ``C``).
    alpha : float
    """

    fit: Similarity3DFit
    kept: BoolArray
    excluded: tuple[int, ...]
    statistic: FloatArray
    dof: NDArray[np.int64]
    p_value: FloatArray
    residual: FloatArray
    sigma_residual: FloatArray
    alpha: float


def _jacobian(fit: Similarity3DFit, x: FloatArray) -> FloatArray:
    """``d(t + s R x)/d(t, d, s)`` (3, 7) in the order of ``cofactor_small_rotation``."""
    Rx = fit.rotation @ x
    J = np.zeros((3, 7))
    J[:, :3] = np.eye(3)
    J[:, 3:6] = -fit.scale * skew(Rx[None, :])[0]
    J[:, 6] = Rx
    return J


def fit_similarity_robust(
    *,
    source: ArrayLike,
    target: ArrayLike,
    target_sigma: ArrayLike,
    source_sigma: ArrayLike = 0.0,
    up: ArrayLike | None = None,
    alpha: float = 0.001,
    max_excluded: int | None = None,
) -> RobustSimilarity:
    """The 7-parameter similarity ``target ~ t + s R source`` with each point tested.

    Parameters
    ----------
    source : (n, 3)
        The points in the model (e.g. intersected from their image measurements).
    target : (n, 3)
        Their given coordinates (e.g. local ENU, m); NaN allowed where not given.
    target_sigma : (n,) or (n, 3)
        Standard deviations of the given coordinates (m); ``inf`` for a component not given
        (planimetric points ``(s, s, inf)``, height points ``(inf, inf, s)``).
    source_sigma : scalar, (n,) or (n, 3)
        Standard deviations of the model points (source units): their own precision, e.g.
        from the intersection, and the model's deformation.
    up : (3,), optional
        The model's approximate up direction (:func:`.similarity3d.fit_similarity3d`).
    alpha : float
        Significance level of each point's test.
    max_excluded : int, optional
        At most this many exclusions (default: as many as leave the datum determined).

    Returns
    -------
    RobustSimilarity

    Raises
    ------
    TooFewPoints, DegenerateConfiguration
        The control does not fix the datum (message from :func:`control_geometry_defect`
        when it applies).
    NoConvergence
        Gauss-Newton did not converge (the start is closed-form: this means inconsistent
        data, not a bad start).
    """
    xs = as_points("source", source, 3)
    n = xs.shape[0]
    xt_raw = np.asarray(target, dtype=np.float64)
    if xt_raw.shape != (n, 3):
        raise ShapeMismatch(f"target: expected shape ({n}, 3), got {xt_raw.shape}")
    same_length(source=xs, target=xt_raw)
    ts = _sigmas("target_sigma", target_sigma, n)
    ss = _sigmas("source_sigma", source_sigma, n)
    if np.any(np.isinf(ss)):
        raise ShapeMismatch("source_sigma: must be finite")
    given = np.isfinite(ts)
    if np.any(~np.isfinite(xt_raw[given])):
        raise ShapeMismatch("target: NaN or infinity in a given (finite sigma) coordinate")
    if np.any(ts[given] <= 0):
        raise ShapeMismatch("target_sigma: a given coordinate needs a sigma > 0")
    if not 0.0 < alpha < 1.0:
        raise ShapeMismatch(f"alpha: must be in (0, 1), got {alpha}")
    xt = np.where(given, xt_raw, 0.0)
    defect = control_geometry_defect(target=xt_raw, target_sigma=ts)
    if defect is not None:
        raise DegenerateConfiguration(defect)
    up_v = None if up is None else as_float_array("up", up).reshape(3)

    def weights(keep: BoolArray, scale: float | None) -> FloatArray:
        var = np.where(given, ts**2, np.inf)
        if scale is not None:
            var = var + (scale**2) * ss**2
        W = np.where(given & keep[:, None], 1.0 / var, 0.0)
        return W

    def fit_on(keep: BoolArray, scale: float | None = None) -> Similarity3DFit:
        """The fit on ``keep``; the model's sigma needs the scale: from a first fit unless
        given (the leave-one-out fits take the current one's)."""
        if scale is None:
            scale = fit_similarity3d(
                source=xs, target=xt, weights=weights(keep, None), up=up_v
            ).scale
        return fit_similarity3d(source=xs, target=xt, weights=weights(keep, scale), up=up_v)

    def test(j: int, keep: BoolArray, scale: float) -> tuple[float, int, FloatArray, FloatArray]:
        rest = keep.copy()
        rest[j] = False
        nan3 = np.full(3, np.nan)
        k = int(given[j].sum())
        if control_geometry_defect(target=xt_raw[rest], target_sigma=ts[rest]) is not None:
            return np.nan, k, nan3, nan3
        try:
            f = fit_on(rest, scale)
        except (DegenerateConfiguration, TooFewPoints, NoConvergence):
            return np.nan, k, nan3, nan3
        v = xt[j] - f.apply(xs[j : j + 1])[0]
        J = _jacobian(f, xs[j])
        R = f.rotation
        C = J @ f.cofactor_small_rotation @ J.T + (f.scale**2) * (R * ss[j] ** 2) @ R.T
        C = C + np.diag(np.where(given[j], ts[j] ** 2, 0.0))
        g = given[j]
        Cg = C[np.ix_(g, g)]
        try:
            stat = float(v[g] @ np.linalg.solve(Cg, v[g]))
        except np.linalg.LinAlgError:
            return np.nan, k, nan3, nan3
        return stat, k, np.where(g, v, np.nan), np.where(g, np.sqrt(np.diag(C)), np.nan)

    keep = np.ones(n, dtype=bool)
    excluded: list[int] = []
    limit = n if max_excluded is None else int(max_excluded)
    while True:
        fit = fit_on(keep)
        stats = [test(j, keep, fit.scale) for j in range(n)]
        stat = np.array([s[0] for s in stats])
        dof = np.array([s[1] for s in stats], dtype=np.int64)
        pv = np.where(np.isfinite(stat), chi2.sf(np.nan_to_num(stat), np.maximum(dof, 1)), np.nan)
        cand = np.flatnonzero(keep & np.isfinite(pv) & (pv < alpha))
        if cand.size == 0 or len(excluded) >= limit:
            break
        worst = int(cand[np.argmin(pv[cand])])
        trial = keep.copy()
        trial[worst] = False
        if control_geometry_defect(target=xt_raw[trial], target_sigma=ts[trial]) is not None:
            break
        keep = trial
        excluded.append(worst)
    return RobustSimilarity(
        fit=fit,
        kept=keep,
        excluded=tuple(excluded),
        statistic=readonly(stat),
        dof=dof,
        p_value=readonly(pv),
        residual=readonly(np.array([s[2] for s in stats])),
        sigma_residual=readonly(np.array([s[3] for s in stats])),
        alpha=float(alpha),
    )


# -- the datum's weak directions ---------------------------------------------------------------


@dataclass(frozen=True)
class WeakDirection:
    """One poorly determined direction of the datum.

    Attributes
    ----------
    kind : {"rotation", "scale"}
    name : str
        What it is, e.g. "rotation about the line on which the control points lie
        (azimuth 73.2 deg)", "tilt about the horizontal axis at azimuth 12.0 deg",
        "rotation about the vertical", "scale".
    axis : (3,)
        The rotation axis (target frame, unit); zeros for the scale.
    sigma : float
        Standard deviation (radians for a rotation, relative for the scale).
    effect_m : float
        The largest displacement of the block's extent points that one sigma makes (m).
    advice : str
        What control would fix it.
    """

    kind: str
    name: str
    axis: FloatArray
    sigma: float
    effect_m: float
    advice: str


@dataclass(frozen=True)
class DatumAssessment:
    """The geometry of the control judged (:func:`assess_datum`).

    Attributes
    ----------
    weak : tuple of WeakDirection
        Directions whose effect at the block's extent exceeds the tolerance, worst first.
    undetermined : bool
        A direction so weak that the datum is not determined (its rotation sigma above
        ``refuse_sigma_rad``; the linearisation is meaningless there).
    reason : str or None
        With ``undetermined``: why, naming the direction and its sigma.
    rotation_sigma_rad : (3,)
        The sigmas of the rotation block's principal directions, largest first.
    scale_sigma : float
        Relative.
    tolerance_m : float
        The effect above which a direction is weak.
    collinearity : float
        Of the planimetric control: the ratio of the smaller to the larger principal extent
        (0: on a line).
    """

    weak: tuple[WeakDirection, ...]
    undetermined: bool
    reason: str | None
    rotation_sigma_rad: FloatArray
    scale_sigma: float
    tolerance_m: float
    collinearity: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON form (the rotation sigmas in degrees; a weak direction without its axis)."""
        return {
            "weak": [
                {
                    "kind": w.kind,
                    "name": w.name,
                    "sigma": w.sigma,
                    "sigma_deg": float(np.degrees(w.sigma)) if w.kind == "rotation" else None,
                    "effect_m": w.effect_m,
                    "advice": w.advice,
                }
                for w in self.weak
            ],
            "rotation_sigma_deg": np.degrees(self.rotation_sigma_rad).tolist(),
            "scale_sigma": self.scale_sigma,
            "tolerance_m": self.tolerance_m,
            "collinearity": self.collinearity,
            "undetermined": self.undetermined,
        }


def _azimuth_deg(v: FloatArray) -> float:
    """Azimuth (deg, from north through east, 0..180 for an axis) of the plan direction."""
    a = float(np.degrees(np.arctan2(v[0], v[1]))) % 180.0
    return a


def assess_datum(
    *,
    fit: Similarity3DFit,
    target: ArrayLike,
    target_sigma: ArrayLike,
    extent: ArrayLike,
    tolerance_m: float | None = None,
    warn_ratio: float = 3.0,
    refuse_sigma_rad: float = float(np.radians(5.0)),
) -> DatumAssessment:
    """Judge the control's geometry from the fit's a-priori covariance.

    Parameters
    ----------
    fit : Similarity3DFit
        The fit (its ``cofactor_small_rotation`` holds the a-priori covariance when the
        weights are inverse variances).
    target : (n, 3), target_sigma : (n,) or (n, 3)
        The control points used (NaN / ``inf`` where a component is not given).
    extent : (p, 3)
        Points spanning the block in the target frame (e.g. projection centres and tie
        points), where the datum's effect is measured.
    tolerance_m : float, optional
        A direction is weak when its effect at the extent exceeds this; default
        ``warn_ratio`` times the median stated sigma of the given components.
    refuse_sigma_rad : float
        A rotation sigma above this makes the datum undetermined.

    Returns
    -------
    DatumAssessment

    Notes
    -----
    The rotation block ``Q_rr`` of the cofactor (small rotations about the target axes, about
    the target origin) is decomposed, ``Q_rr = sum l_i a_i a_i'``; ``sigma_i = sqrt(l_i)``
    and the effect of direction ``a_i`` at an extent point ``P`` is ``sigma_i |a_i x (P -
    c)|`` with ``c`` the origin; that of the scale ``sigma_s |P - c|`` (Foerstner & Wrobel,
    sec. 4.5). The a-priori covariance is scaled by ``max(1, sigma0^2)`` when the fit has 5
    or more degrees of freedom.
    """
    xt = np.asarray(target, dtype=np.float64)
    ts = _sigmas("target_sigma", target_sigma, xt.shape[0])
    P = as_points("extent", extent, 3, minimum=1)
    Q = np.array(fit.cofactor_small_rotation)
    if fit.sigma0 is not None and fit.dof >= 5:
        Q = Q * max(1.0, fit.sigma0**2)
    given = np.isfinite(ts)
    if tolerance_m is None:
        tolerance_m = warn_ratio * float(np.median(ts[given]))
    # Rotation is about the target origin: the extent relative to it.
    Qr = 0.5 * (Q[3:6, 3:6] + Q[3:6, 3:6].T)
    lam, vec = np.linalg.eigh(Qr)
    order = np.argsort(lam)[::-1]
    lam, vec = np.maximum(lam[order], 0.0), vec[:, order]
    sig = np.sqrt(lam)
    s_sigma = float(np.sqrt(max(Q[6, 6], 0.0)) / fit.scale)
    plan = np.all(given[:, :2], axis=1)
    height = given[:, 2]
    xy = xt[plan, :2]
    col = 0.0
    line_dir = np.array([1.0, 0.0])
    if xy.shape[0] >= 2:
        _, sv, Vt = np.linalg.svd(xy - xy.mean(axis=0), full_matrices=False)
        col = float(sv[1] / sv[0]) if sv.size > 1 and sv[0] > 0 else 0.0
        line_dir = Vt[0]
    hxy = xt[height & plan, :2] if np.any(height & plan) else np.zeros((0, 2))
    if hxy.shape[0] >= 3:
        hsv = np.linalg.svd(hxy - hxy.mean(axis=0), compute_uv=False)
        heights_span = bool(hsv[1] > 0.2 * hsv[0])
    else:
        heights_span = False
    n_h = int(height.sum())
    r_block = float(np.max(np.linalg.norm(P[:, :2], axis=1)))
    r_ctrl = float(np.max(np.linalg.norm(xy, axis=1))) if xy.size else 0.0
    weak: list[WeakDirection] = []
    for i in range(3):
        a = vec[:, i] / np.linalg.norm(vec[:, i])
        effect = float(sig[i] * np.max(np.linalg.norm(np.cross(a[None, :], P), axis=1)))
        if effect <= tolerance_m and sig[i] <= refuse_sigma_rad:
            continue
        if abs(a[2]) > 0.7:
            name = "rotation about the vertical"
            advice = "planimetric control far apart, on opposite sides of the block"
            if r_ctrl < 0.5 * r_block:
                name += f" (the control covers {r_ctrl:.0f} m of the block's {r_block:.0f} m)"
        else:
            h = a[:2] / np.linalg.norm(a[:2])
            az = _azimuth_deg(a)
            along = abs(float(h @ line_dir)) > np.cos(np.radians(30.0))
            if col < 0.25 and along:
                name = (
                    f"rotation about the line on which the control points lie (azimuth "
                    f"{az:.1f} deg; their spread across it is {100 * col:.0f} % of their "
                    "length)"
                )
                advice = "control away from that line, with heights (components 'xyz' or 'z')"
            elif not heights_span:
                name = (
                    f"tilt about the horizontal axis at azimuth {az:.1f} deg (heights "
                    f"given at {n_h} point(s){'' if n_h < 3 else ', nearly on a line'})"
                )
                advice = "heights at 3 or more points spread over the block"
            else:
                name = f"tilt about the horizontal axis at azimuth {az:.1f} deg"
                advice = "height control spread over the whole block"
        weak.append(WeakDirection("rotation", name, readonly(a), float(sig[i]), effect, advice))
    s_effect = s_sigma * float(np.max(np.linalg.norm(P, axis=1)))
    if s_effect > tolerance_m:
        weak.append(
            WeakDirection(
                "scale",
                "scale"
                + (
                    f" (the control covers {r_ctrl:.0f} m of the block's {r_block:.0f} m)"
                    if r_ctrl < 0.5 * r_block
                    else ""
                ),
                readonly(np.zeros(3)),
                s_sigma,
                s_effect,
                "planimetric control far apart, on opposite sides of the block",
            )
        )
    weak.sort(key=lambda w: -w.effect_m)
    bad = [w for w in weak if w.kind == "rotation" and w.sigma > refuse_sigma_rad]
    reason = None
    if bad:
        w = bad[0]
        reason = (
            f"the control does not determine the datum: {w.name} has a standard deviation "
            f"of {np.degrees(w.sigma):.1f} deg (it moves the block's edge by "
            f"{w.effect_m:.1f} m); needed: {w.advice}"
        )
    return DatumAssessment(
        weak=tuple(weak),
        undetermined=bool(bad),
        reason=reason,
        rotation_sigma_rad=readonly(sig),
        scale_sigma=s_sigma,
        tolerance_m=float(tolerance_m),
        collinearity=col,
    )


# -- the datum rule ------------------------------------------------------------------------------

#: The fewest control points that can fix a 7-parameter datum (3 not on one line, with heights).
MIN_CONTROL_POINTS = 3
#: The fewest GNSS positions of images that can fix it instead.
MIN_GNSS_POSITIONS = 3


@dataclass(frozen=True)
class DatumVerdict:
    """Whether control or GNSS can fix the datum (:func:`datum_verdict`).

    Attributes
    ----------
    source : {"control", "gnss"} or None
        What fixes the datum: the control when it can, else the GNSS positions when there
        are enough; None when neither can.
    control_defect : str or None
        Why the control cannot fix the datum (None: it can).
    n_control, n_gnss : int
        The control points and GNSS positions counted.
    """

    source: Literal["control", "gnss"] | None
    control_defect: str | None
    n_control: int
    n_gnss: int


def datum_verdict(*, target: ArrayLike, target_sigma: ArrayLike, n_gnss: int) -> DatumVerdict:
    """The datum rule: can this control, or else these GNSS positions, fix the datum?

    The one rule of the service, asked at the job's submission, at ingest and in the
    absolute stage (each with the control and GNSS it knows there: measured points, then
    points intersected in the oriented images). The control fixes the datum with at least
    :data:`MIN_CONTROL_POINTS` points and no defect of :func:`control_geometry_defect`
    (heights at one point or more, 2 or more planimetric points, not all on one line in
    plan); else :data:`MIN_GNSS_POSITIONS` GNSS positions of images fix it. A 7-parameter
    similarity (3 shifts, 3 rotations, scale) needs plan coordinates at 2 points (plan shift,
    rotation about the vertical, scale) and heights for the vertical shift and the tilts
    (Kraus, "Photogrammetry", vol. 2, sec. 4.5); height-only control (components 'z') fixes
    none of the plan parameters, so 3 height points alone are refused. How well a datum
    that passes is fixed (e.g. heights at 2 points, control nearly on a line) is judged from
    the fit by :func:`assess_datum`.

    Parameters
    ----------
    target : (n, 3), target_sigma : (n,) or (n, 3)
        As :func:`control_geometry_defect` (``inf`` sigma: the component is not given).
    n_gnss : int
        GNSS positions of images.
    """
    xt = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    n = xt.shape[0]
    if n == 0:
        defect: str | None = "no control point"
    else:
        defect = control_geometry_defect(target=xt, target_sigma=target_sigma)
    if defect is None and n < MIN_CONTROL_POINTS:
        defect = f"{n} control point(s), at least {MIN_CONTROL_POINTS} needed"
    source: Literal["control", "gnss"] | None = None
    if defect is None:
        source = "control"
    elif n_gnss >= MIN_GNSS_POSITIONS:
        source = "gnss"
    return DatumVerdict(source, defect, n, int(n_gnss))


# -- placing a model by its control --------------------------------------------------------------


@dataclass(frozen=True)
class Placement:
    """A model placed in the target frame by its control (:func:`place_by_control`).

    Attributes
    ----------
    robust : RobustSimilarity
        The tested similarity model -> target frame (its ``fit``, ``kept``, ``excluded``).
    target : (n, 3)
        The given coordinates in the target frame; a component not given holds the
        model's value (heights) or the start's, so it is finite.
    assessment : DatumAssessment
        The datum judged on the kept points at the model's extent.
    """

    robust: RobustSimilarity
    target: FloatArray
    assessment: DatumAssessment


def _identity(xyz: FloatArray) -> FloatArray:
    return xyz


def place_by_control(
    *,
    source: ArrayLike,
    source_sigma: ArrayLike,
    given: ArrayLike,
    given_sigma: ArrayLike,
    extent: ArrayLike,
    source_gsd: float,
    up: ArrayLike | None = None,
    height_start: float = 0.0,
    to_target: Callable[[FloatArray], FloatArray] = _identity,
    from_target: Callable[[FloatArray], FloatArray] = _identity,
) -> Placement:
    """Put a model (its own arbitrary frame) into the target frame by its control.

    The robust similarity (:func:`fit_similarity_robust`: each point tested by leaving it
    out, against its stated sigma and the model point's precision) maps the model points
    ``source`` onto their given coordinates, converted to the target frame by
    ``to_target``. A height not given (planimetric control) starts at ``height_start`` and
    is then taken from the model (the fit's prediction, back through ``from_target``) and
    the similarity fitted once more: the target frame may be curved against the given one
    (a local ENU frame against a projected CRS), so a planimetric point's target position
    depends on its height. The datum is then judged (:func:`assess_datum`) at the model's
    ``extent`` with the tolerance ``max(3 median stated sigma, 3 GSD)``.

    Parameters
    ----------
    source : (n, 3), source_sigma : (n,) or (n, 3)
        The control points in the model and their standard deviations (model units).
    given : (n, 3), given_sigma : (n,) or (n, 3)
        Their given coordinates (NaN where not given) and standard deviations (``inf``
        where not given), in the frame of ``to_target``.
    extent : (p, 3)
        Points spanning the model (e.g. projection centres and tie points), model frame.
    source_gsd : float
        The model's ground sample distance (model units).
    up : (3,), optional
        The model's approximate up direction.
    height_start : float
        The height of a planimetric point before the first fit (given frame).
    to_target, from_target : callable
        ``(n, 3) -> (n, 3)``: the given frame to the target frame and back (default: the
        same frame).

    Returns
    -------
    Placement
        ``assessment.undetermined`` says that the control does not fix the datum.

    Raises
    ------
    TooFewPoints, DegenerateConfiguration, NoConvergence
        From :func:`fit_similarity_robust`.
    """
    src = as_points("source", source, 3)
    xyz = np.asarray(given, dtype=np.float64)
    if xyz.shape != src.shape:
        raise ShapeMismatch(f"given: expected shape {src.shape}, got {xyz.shape}")
    ts = _sigmas("given_sigma", given_sigma, xyz.shape[0])

    def target_of(z_fill: FloatArray) -> FloatArray:
        filled = xyz.copy()
        filled[:, 2] = np.where(np.isfinite(filled[:, 2]), filled[:, 2], z_fill)
        return np.asarray(to_target(filled), dtype=np.float64)

    def fit(target: FloatArray) -> RobustSimilarity:
        return fit_similarity_robust(
            source=src, target=target, target_sigma=ts, source_sigma=source_sigma, up=up
        )

    target = target_of(np.full(len(xyz), height_start))
    rob = fit(target)
    if not np.all(np.isfinite(xyz[:, 2])):
        # the missing heights from the model, then once more (the frame's curvature)
        target = target_of(np.asarray(from_target(rob.fit.apply(src)))[:, 2])
        rob = fit(target)
    f, kept = rob.fit, rob.kept
    x = as_points("extent", extent, 3, minimum=1)
    ext = f.translation + f.scale * x @ f.rotation.T
    tk = ts[kept]
    assessment = assess_datum(
        fit=f,
        target=np.where(np.isfinite(ts), target, np.nan)[kept],
        target_sigma=tk,
        extent=ext,
        tolerance_m=max(3.0 * float(np.median(tk[np.isfinite(tk)])), 3.0 * (source_gsd * f.scale)),
    )
    return Placement(rob, readonly(target), assessment)
