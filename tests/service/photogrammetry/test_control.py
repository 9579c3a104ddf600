"""Robust similarity with mixed components and datum judgement (service.photogrammetry.control)
on seeded synthetic control sets with known truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.photogrammetry.control import (
    assess_datum,
    control_geometry_defect,
    datum_verdict,
    fit_similarity_robust,
    place_by_control,
)
from service.photogrammetry.errors import DegenerateConfiguration
from service.photogrammetry.similarity3d import fit_similarity3d


def _scene(seed: int, n: int = 10, *, line: bool = False):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    X = np.column_stack(
        [rng.uniform(-800, 800, n), rng.uniform(-500, 500, n), rng.normal(0, 30, n)]
    )
    if line:
        X[:, 1] = rng.normal(0, 10, n)
    R = Rotation.random(random_state=seed).as_matrix()  # any model orientation
    s, t = float(rng.uniform(1e-3, 10)), rng.normal(0, 100, 3)
    x = (X - t) @ R / s  # model: X = t + s R x
    up = R.T @ np.array([0.0, 0.0, 1.0])
    return rng, X, x, R, s, up


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(Ra @ Rb.T).magnitude()))


@pytest.mark.parametrize("seed", range(8))
def test_handheld_planimetric_control_converges_from_any_orientation(seed: int) -> None:
    """2 m handheld GPS, heights at 3 points only, model in a random orientation: the fit
    converges to the truth within what the sigmas allow, no point excluded."""
    rng, X, x, R, s, up = _scene(seed)
    sig = np.full((10, 3), 2.0)
    sig[3:, 2] = np.inf
    given = X + rng.normal(0, 2.0, X.shape)
    given[np.isinf(sig)] = np.nan
    r = fit_similarity_robust(source=x, target=given, target_sigma=sig, up=up)
    assert r.excluded == ()
    assert r.kept.all()
    assert abs(r.fit.scale / s - 1) < 5e-3
    # within 4 times the fit's own predicted sigma of the worst rotation direction
    q = r.fit.cofactor_small_rotation[3:6, 3:6]
    assert _angle_deg(r.fit.rotation, R) < 4 * np.degrees(np.sqrt(np.linalg.eigvalsh(q)[-1]))
    # the prediction of the points within 4 sigma of the stated 2 m in plan
    pred = r.fit.apply(x)
    assert np.max(np.abs(pred[:, :2] - X[:, :2])) < 8.0


@pytest.mark.parametrize("seed", range(6))
def test_a_wrong_point_is_named_by_its_own_sigma(seed: int) -> None:
    """One point 30 m off among points of 2 m sigma is excluded; a 30 m error is not
    excluded when that point's stated sigma is 20 m (no fixed distance)."""
    rng, X, x, R, _s, up = _scene(seed)
    sig = np.full((10, 3), 2.0)
    given = X + rng.normal(0, 2.0, X.shape)
    given[4, :2] += [30.0, -5.0]
    r = fit_similarity_robust(source=x, target=given, target_sigma=sig, up=up)
    assert r.excluded == (4,)
    assert r.p_value[4] < 1e-6
    assert _angle_deg(r.fit.rotation, R) < 0.5
    sig[4] = 20.0
    r = fit_similarity_robust(source=x, target=given, target_sigma=sig, up=up)
    assert r.excluded == ()


def test_millimetre_control_and_model_precision() -> None:
    """5 mm control: a 5 cm error is found; with a 10 cm model precision it is not."""
    rng, X, x, _R, s, _up = _scene(11)
    sig = np.full((10, 3), 0.005)
    given = X + rng.normal(0, 0.005, X.shape)
    given[2, 2] += 0.05
    r = fit_similarity_robust(source=x, target=given, target_sigma=sig)
    assert r.excluded == (2,)
    r = fit_similarity_robust(source=x, target=given, target_sigma=sig, source_sigma=0.1 / s)
    assert r.excluded == ()


def test_height_only_points_fix_the_tilt() -> None:
    """3 full + 4 planimetric + 3 height-only points recover the rotation."""
    rng, X, x, R, _s, up = _scene(5)
    sig = np.full((10, 3), 0.02)
    sig[3:7, 2] = np.inf
    sig[7:, :2] = np.inf
    given = X + rng.normal(0, 0.02, X.shape)
    r = fit_similarity_robust(source=x, target=given, target_sigma=sig, up=up)
    assert _angle_deg(r.fit.rotation, R) < 0.01
    assert r.dof.tolist() == [3] * 3 + [2] * 4 + [1] * 3


def test_levelled_start_with_up_in_similarity3d() -> None:
    """fit_similarity3d's partial-control start with ``up`` works at any tilt (without it a
    model turned over cannot be started from a levelled assumption)."""
    _rng, X, x, R, _s, up = _scene(2)
    W = np.ones((10, 3))
    W[2:, 2] = 0.0  # 2 full points, heights at 2 more points below
    W[8:, :2] = 0.0
    W[8:, 2] = 1.0
    fit = fit_similarity3d(source=x, target=X, weights=W, up=up)
    assert _angle_deg(fit.rotation, R) < 1e-6


def test_undetermined_datums_are_refused_with_the_reason() -> None:
    X = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 0]])
    xy_only = np.full((4, 3), 1.0)
    xy_only[:, 2] = np.inf
    assert "no control point has a height" in str(
        control_geometry_defect(target=X, target_sigma=xy_only)
    )
    line = X.copy()
    line[:, 1] = 0.0
    assert "one line" in str(control_geometry_defect(target=line, target_sigma=1.0))
    assert control_geometry_defect(target=X, target_sigma=1.0) is None
    with pytest.raises(DegenerateConfiguration, match="no control point has a height"):
        fit_similarity_robust(source=X, target=X, target_sigma=xy_only)


def test_nearly_collinear_control_names_the_rotation_about_its_line() -> None:
    """Control on a line (10 m scatter across 1600 m) with 2 m sigma: the rotation about the
    line is named with its sigma; the predicted sigma agrees with a Monte Carlo of the fit
    (200 runs, within 15 %)."""
    rng, X, x, R, _s, _up = _scene(3, line=True)
    sig = np.full((10, 3), 2.0)
    ext = np.column_stack([rng.uniform(-800, 800, 50), rng.uniform(-500, 500, 50), np.zeros(50)])
    fit = fit_similarity3d(
        source=x, target=X + rng.normal(0, 2, X.shape), weights=np.full(10, 0.25)
    )
    a = assess_datum(fit=fit, target=X, target_sigma=sig, extent=ext)
    assert a.weak
    assert a.weak[0].kind == "rotation"
    assert "line on which the control points lie" in a.weak[0].name
    axis = a.weak[0].axis
    assert abs(axis[0]) > 0.95  # the line runs east-west
    # Monte Carlo of the rotation about the line
    angles = []
    for _ in range(200):
        f = fit_similarity3d(
            source=x, target=X + rng.normal(0, 2, X.shape), weights=np.full(10, 0.25)
        )
        rv = Rotation.from_matrix(f.rotation @ R.T).as_rotvec()
        angles.append(float(rv @ axis))
    mc = float(np.std(angles))
    assert mc == pytest.approx(a.weak[0].sigma, rel=0.15)
    assert a.weak[0].effect_m > a.tolerance_m


def test_well_spread_control_has_no_weak_direction_and_far_off_line_refuses() -> None:
    rng, X, x, R, s, _up = _scene(4)
    sig = np.full((10, 3), 0.05)
    fit = fit_similarity3d(source=x, target=X, weights=np.full(10, 1 / 0.05**2))
    a = assess_datum(fit=fit, target=X, target_sigma=sig, extent=X)
    assert a.weak == ()
    assert not a.undetermined
    # points within 0.5 m of a line with 2 m heights: the rotation about it is undetermined
    rng, X, x, R, s, _up = _scene(6, line=True)
    X[:, 1] = rng.normal(0, 0.5, 10)
    X[:, 2] = rng.normal(0, 0.5, 10)  # flat: the plan coordinates cannot fix the tilt either
    x = (X - 0) @ R / s
    fit = fit_similarity3d(source=x, target=X, weights=np.full(10, 0.25))
    a = assess_datum(fit=fit, target=X, target_sigma=2.0, extent=X * [1, 0, 1] + [0, 500, 0])
    assert a.undetermined
    assert a.reason is not None
    assert "does not determine the datum" in a.reason


def test_one_corner_control_names_the_vertical_rotation_or_scale() -> None:
    rng = np.random.default_rng(9)
    X = np.column_stack([rng.uniform(0, 100, 6), rng.uniform(0, 100, 6), rng.normal(0, 5, 6)])
    fit = fit_similarity3d(
        source=X, target=X + rng.normal(0, 0.5, X.shape), weights=np.full(6, 4.0)
    )
    ext = np.array([[3000.0, 2000, 0], [-3000, -2000, 0], [3000, -2000, 0]])
    a = assess_datum(fit=fit, target=X, target_sigma=0.5, extent=ext)
    names = " ".join(w.name for w in a.weak)
    assert "covers" in names


def test_two_heights_and_planimetric_control_converge_for_20_orientations() -> None:
    """The e2e case that once did not converge: 6 perimeter points of 2 m sigma, heights at
    2 of them only (the tilt about their line held by the relief alone): converges for
    20 random model orientations (Gauss-Newton oscillated there before the line search;
    seeds 41, 47, 57, 62 of 0..199 did not converge), and within 5 of its own predicted
    sigmas of the truth in at least 18 of them (the
    linearised sigma of a 1-2 deg weak tilt is itself approximate)."""
    good = 0
    for seed in (41, 47, 57, 62, *range(16)):
        rng = np.random.default_rng(seed)
        X = np.array([[-600, -400], [600, -400], [-600, 400], [600, 400], [-600, 0], [600, 0]])
        X = np.column_stack([X, rng.normal(0, 40, 6)]).astype(float)
        R = Rotation.random(random_state=seed).as_matrix()
        x = X @ R / 0.01
        sig = np.full((6, 3), 2.0)
        sig[[0, 1, 3, 4], 2] = np.inf
        given = np.where(np.isinf(sig), np.nan, X + rng.normal(0, 2, X.shape))
        r = fit_similarity_robust(
            source=x, target=given, target_sigma=sig, source_sigma=30.0, up=R.T @ [0, 0, 1]
        )
        q = r.fit.cofactor_small_rotation[3:6, 3:6]
        worst = np.degrees(np.sqrt(np.linalg.eigvalsh(q)[-1]))
        good += _angle_deg(r.fit.rotation, R) < 5 * worst + 1e-3
    assert good >= 18


def test_leave_one_out_statistic_is_chi2_with_the_model_noise() -> None:
    """Good points with noise in both the given coordinates (their stated sigma, mixed
    components) and the model points (``source_sigma``): each point's statistic is chi^2
    with its number of components, so its mean over 25 seeded sets of 10 points is its
    degrees of freedom (within 20 %: 250 values; 40 sets gave 0.98); without the model's
    sigma it is inflated (40 sets: 1.33)."""
    ratios, ratios_without = [], []
    for seed in range(25):
        rng, X, x, _R, s, up = _scene(100 + seed)
        sig = np.full((10, 3), 0.5)
        sig[::3, 2] = np.inf  # a third of the points planimetric
        sig[[1, 5], :2] = np.inf  # two height points
        x_noisy = x + rng.normal(0, 0.3 / s, x.shape)  # 0.3 m of model noise
        given = np.where(np.isinf(sig), np.nan, X + rng.normal(0, 1, X.shape) * sig)
        r = fit_similarity_robust(
            source=x_noisy,
            target=given,
            target_sigma=sig,
            source_sigma=0.3 / s,
            up=up,
            alpha=1e-9,
        )
        ratios.extend((r.statistic / r.dof).tolist())
        r0 = fit_similarity_robust(
            source=x_noisy, target=given, target_sigma=sig, up=up, alpha=1e-9
        )
        ratios_without.extend((r0.statistic / r0.dof).tolist())
    assert np.mean(ratios) == pytest.approx(1.0, rel=0.2)
    assert np.mean(ratios_without) > 1.15


# -- the datum rule (datum_verdict) ------------------------------------------------------------


def test_datum_rule_refuses_height_only_control_unless_gnss() -> None:
    """3 height-only points (spread, not on a line) fix no plan parameter: refused, with GNSS
    positions of 3 images the GNSS; 3 full points not on a line: the control; on a line:
    refused with the line named; 2 heights + 1 planimetric point: passed (their weak tilt is
    judged from the fit, assess_datum); no control and 2 GNSS positions: refused."""
    X = np.array([[0.0, 0, 300], [800, 50, 310], [400, 700, 305]])
    z_only = np.full((3, 3), np.inf)
    z_only[:, 2] = 0.01
    v = datum_verdict(target=X, target_sigma=z_only, n_gnss=0)
    assert v.source is None
    assert "0 control point(s) with planimetric coordinates: the plan position" in str(
        v.control_defect
    )
    assert (v.n_control, v.n_gnss) == (3, 0)
    v = datum_verdict(target=X, target_sigma=z_only, n_gnss=3)
    assert v.source == "gnss"
    assert v.control_defect is not None
    assert datum_verdict(target=X, target_sigma=0.02, n_gnss=0).source == "control"
    line = X.copy()
    line[:, 1] = 0.0
    v = datum_verdict(target=line, target_sigma=0.02, n_gnss=2)
    assert v.source is None
    assert "one line" in str(v.control_defect)
    mixed = np.full((3, 3), 0.02)
    mixed[2, 2] = np.inf
    assert datum_verdict(target=X, target_sigma=mixed, n_gnss=0).source == "control"
    v = datum_verdict(target=np.zeros((0, 3)), target_sigma=np.zeros((0, 3)), n_gnss=2)
    assert v.source is None
    assert v.control_defect == "no control point"
    assert datum_verdict(target=X[:2], target_sigma=0.02, n_gnss=0).source is None


# -- placing a model by its control (place_by_control) ------------------------------------------


def _placing(seed: int, *, wrong: int | None = None):  # type: ignore[no-untyped-def]
    """10 control points of 5 cm (heights at the first 4 only), their model in a random
    orientation; the given frame is the target frame shifted by ``OFFSET`` (a stand-in for
    a projected CRS against a local frame); ``wrong`` puts one point 3 m off in plan."""
    rng, X, x, R, s, up = _scene(seed)
    sig = np.full((10, 3), 0.05)
    sig[4:, 2] = np.inf
    given = X + rng.normal(0, 0.05, X.shape) + OFFSET
    given[4:, 2] = np.nan
    if wrong is not None:
        given[wrong, :2] += [3.0, -1.0]
    extent = np.vstack([x, x.mean(axis=0) + (x - x.mean(axis=0)) * 1.2])
    return X, x, R, s, up, given, sig, extent


OFFSET = np.array([460000.0, 5550000.0, 0.0])


@pytest.mark.parametrize("seed", range(4))
def test_placing_names_the_planted_wrong_control_point(seed: int) -> None:
    """A point 3.2 m off among points of 5 cm is left out by its leave-one-out test (with
    p < 1e-6) and named; the rest place the model within 4 times the fit's own sigma of the
    worst rotation direction (heights at 4 points) and 2e-4 in scale, the missing heights of
    the planimetric points come from the model (within 0.3 m: the 5 cm control over 1600 m,
    the heights from 4 points), the datum is determined."""
    wrong = 5 + seed % 5
    X, x, R, s, up, given, sig, extent = _placing(seed, wrong=wrong)
    pl = place_by_control(
        source=x,
        source_sigma=0.0,
        given=given,
        given_sigma=sig,
        extent=extent,
        source_gsd=0.05 / s,
        up=up,
        height_start=0.0,
        to_target=lambda xyz: xyz - OFFSET,
        from_target=lambda enu: enu + OFFSET,
    )
    rob = pl.robust
    assert rob.excluded == (wrong,)
    assert rob.p_value[wrong] < 1e-6
    q = rob.fit.cofactor_small_rotation[3:6, 3:6]
    assert _angle_deg(rob.fit.rotation, R) < 4 * np.degrees(np.sqrt(np.linalg.eigvalsh(q)[-1]))
    assert abs(rob.fit.scale / s - 1) < 2e-4
    assert np.all(np.isfinite(pl.target))
    assert np.max(np.abs(pl.target[4:, 2] - X[4:, 2])) < 0.3
    assert not pl.assessment.undetermined


@pytest.mark.parametrize("seed", range(4))
def test_placing_good_control_excludes_nothing(seed: int) -> None:
    _X, x, R, s, up, given, sig, extent = _placing(seed)
    pl = place_by_control(
        source=x,
        source_sigma=0.0,
        given=given - OFFSET,
        given_sigma=sig,
        extent=extent,
        source_gsd=0.05 / s,
        up=up,
    )
    assert pl.robust.excluded == ()
    assert pl.robust.kept.all()
    q = pl.robust.fit.cofactor_small_rotation[3:6, 3:6]
    worst_deg = np.degrees(np.sqrt(np.linalg.eigvalsh(q)[-1]))
    assert _angle_deg(pl.robust.fit.rotation, R) < 4 * worst_deg
    # the tolerance of the weak directions: 3 times the 5 cm sigma (3 GSD is as much)
    assert pl.assessment.tolerance_m == pytest.approx(0.15, rel=1e-3)


def test_placing_refuses_control_that_cannot_fix_the_datum() -> None:
    _X, x, _R, s, up, given, sig, extent = _placing(0)
    sig[:, 2] = np.inf
    with pytest.raises(DegenerateConfiguration, match="no control point has a height"):
        place_by_control(
            source=x, source_sigma=0.0, given=given - OFFSET, given_sigma=sig, extent=extent,
            source_gsd=0.05 / s, up=up,
        )  # fmt: skip
