"""Distortion models: hand-computed values on the seed's table, inverses, OpenCV."""

from __future__ import annotations

import copy
import math
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from service.photogrammetry.calibration import CalibrationError, CameraCalibration
from service.photogrammetry.distortion import (
    BrownDistortion,
    NoDistortion,
    RadialTableDistortion,
    distortion_from_calibration,
    fit_odd_polynomial,
    format_grid,
)
from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NoConvergence,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)

from .test_calibration import DIGITAL, LMK15

R = np.array([0, 20, 40, 60, 80, 100, 120, 140], dtype=float)
MEAN = np.array([0, 1, 1, 0, -3, -1, 3, 3], dtype=float)  # the seed's "průměr" row (um)
ROWS = {
    "5": np.array([0, 1, 1, -2, -7, -4, 1, 5], dtype=float),
    "6": np.array([0, 1, 1, 2, 0, 2, 5, 1], dtype=float),
    "7": np.array([0, 2, 1, 0, -3, -2, 2, 3], dtype=float),
    "8": np.array([0, 1, 1, 0, -2, -1, 3, 2], dtype=float),
}
SEED = CameraCalibration.from_dict(LMK15)
PPA = np.array([0.015, 0.006])


def _linear_mean() -> RadialTableDistortion:
    m = distortion_from_calibration(calibration=SEED, interpolation="linear", use="mean")
    assert isinstance(m, RadialTableDistortion)
    return m


# ----------------------------------------------------------------------------- linear, by hand


def test_linear_to_measured_by_hand() -> None:
    m = _linear_mean()
    ideal = np.array([[70.0, 0.0], [30.0, 40.0], [0.0, 130.0], [-56.0, -42.0], [80.0, 0.0]])
    # r = 70 lies halfway between 60 (0 um) and 80 (-3 um): dr = (0 + -3)/2 = -1.5 um, so the
    #   point moves 0.0015 mm inwards along its ray: (70 - 0.0015, 0).
    # r = 50 (the point (30, 40)) halfway between 40 (1 um) and 60 (0 um): dr = 0.5 um; the
    #   factor is 1 + 0.0005/50 = 1.00001: (30.0003, 40.0004).
    # r = 130 halfway between 120 (3 um) and 140 (3 um): dr = 3 um: (0, 130.003).
    # (-56, -42) has r = 70 again: factor 1 - 0.0015/70.
    # r = 80 is a table radius: dr = -3 um.
    expected = np.array(
        [
            [69.9985, 0.0],
            [30.0003, 40.0004],
            [0.0, 130.003],
            [-56.0 * (1 - 0.0015 / 70), -42.0 * (1 - 0.0015 / 70)],
            [79.997, 0.0],
        ]
    )
    assert_allclose(m.to_measured(ideal), expected, rtol=0, atol=1e-12)
    assert_allclose(m.dr_um(radius_mm=[70.0, 50.0, 130.0]), [-1.5, 0.5, 3.0], atol=1e-12)


def test_linear_to_ideal_by_hand() -> None:
    m = _linear_mean()
    measured = np.array([[30.0, 40.0], [0.0, -100.0], [69.9985, 0.0]])
    # (30, 40): r_m = 50. Look for r_i in [40, 60], where dr(r) = 1 - (r - 40)/20 um
    #   = (3 - 0.05 r) um. r_i + (3 - 0.05 r_i) 1e-3 = 50  =>  r_i = 49.997 / 0.99995.
    r1 = 49.997 / 0.99995
    # (0, -100): r_m = 100, dr(100) = -1 um so r_i ~ 100.001 lies in [100, 120], where
    #   dr(r) = -1 + 0.2 (r - 100) um = (0.2 r - 21) um. r_i + (0.2 r_i - 21) 1e-3 = 100
    #   =>  r_i = 100.021 / 1.0002 (= 100.0009998, inside the segment as assumed).
    r2 = 100.021 / 1.0002
    # (69.9985, 0): the measured image of (70, 0) (test above).
    expected = np.array([[30.0 * r1 / 50, 40.0 * r1 / 50], [0.0, -r2], [70.0, 0.0]])
    assert_allclose(m.to_ideal(measured), expected, rtol=0, atol=1e-10)
    # The first-order correction x_m (1 - dr(r_m)/r_m) of the seed is 1.5e-8 mm off here.
    first_order = 30.0 * (1 - 0.0005 / 50)
    assert abs(first_order - 30.0 * r1 / 50) > 1e-8


def test_linear_beyond_the_table_continues_the_last_segment() -> None:
    m = _linear_mean()
    # The last segment (120 -> 140: 3 -> 3 um) is flat, so dr stays 3 um out to the corner.
    assert_allclose(m.dr_um(radius_mm=[150.0, 155.6]), [3.0, 3.0], atol=1e-12)
    # A synthetic row with a sloping end: 140 -> 160: 3 -> 5 um, so 170 mm gives 6 um.
    t = RadialTableDistortion.symmetric(
        radius_mm=[0, 140, 160], distortion_um=[0, 3, 5], interpolation="linear"
    )
    assert_allclose(t.dr_um(radius_mm=170.0), 6.0, atol=1e-12)


# ----------------------------------------------------------------------------- cubic


def _reference_spline(r: np.ndarray, y: np.ndarray) -> Any:
    """The C2 cubic spline with s''(0) = 0 and not-a-knot at the far end, by its own linear
    system (4 coefficients a + b t + c t^2 + d t^3 per segment): values at both ends of every
    segment, continuity of s' and s'' at the interior knots, s''(r_0) = 0, and s''' continuous
    at the last interior knot. Beyond the last radius: s(r_n) + s'(r_n) (r - r_n)."""
    n = r.shape[0] - 1
    h = np.diff(r)
    a = np.zeros((4 * n, 4 * n))
    b = np.zeros(4 * n)
    row = 0
    for j in range(n):
        a[row, 4 * j] = 1.0
        b[row] = y[j]
        row += 1
        a[row, 4 * j : 4 * j + 4] = [1.0, h[j], h[j] ** 2, h[j] ** 3]
        b[row] = y[j + 1]
        row += 1
    for j in range(n - 1):
        a[row, 4 * j : 4 * j + 4] = [0.0, 1.0, 2 * h[j], 3 * h[j] ** 2]
        a[row, 4 * (j + 1) + 1] = -1.0
        row += 1
        a[row, 4 * j : 4 * j + 4] = [0.0, 0.0, 2.0, 6 * h[j]]
        a[row, 4 * (j + 1) + 2] = -2.0
        row += 1
    a[row, 2] = 2.0  # s''(0) = 0
    row += 1
    a[row, 4 * (n - 2) + 3] = 1.0  # d_{n-2} = d_{n-1}
    a[row, 4 * (n - 1) + 3] = -1.0
    coef = np.linalg.solve(a, b).reshape(n, 4)

    def evaluate(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        j = np.clip(np.searchsorted(r, np.minimum(x, r[-1]), side="right") - 1, 0, n - 1)
        t = np.minimum(x, r[-1]) - r[j]
        c0, c1, c2, c3 = coef[j].T
        val = c0 + c1 * t + c2 * t**2 + c3 * t**3
        end_t = h[-1]
        end = coef[-1] @ [1, end_t, end_t**2, end_t**3]
        slope = coef[-1] @ [0, 1, 2 * end_t, 3 * end_t**2]
        return np.where(x > r[-1], end + slope * (x - r[-1]), val)

    return evaluate


def test_cubic_matches_an_independent_spline() -> None:
    m = distortion_from_calibration(calibration=SEED, interpolation="cubic")
    assert isinstance(m, RadialTableDistortion)
    ref = _reference_spline(R, MEAN)
    radii = np.array([0.0, 10.0, 20.0, 50.0, 70.0, 80.0, 110.0, 130.0, 140.0, 150.0, 155.6])
    dr_ref = ref(radii)
    assert_allclose(dr_ref[[0, 2, 5, 8]], [0.0, 1.0, -3.0, 3.0], atol=1e-12)  # the knots
    assert_allclose(m.dr_um(radius_mm=radii), dr_ref, rtol=0, atol=1e-12)
    # to_measured by the convention's formula, along an arbitrary direction.
    u = np.array([0.6, -0.8])
    ideal = radii[:, None] * u
    expected = (
        ideal * (1 + np.divide(dr_ref / 1000, radii, where=radii > 0, out=np.zeros(11)))[:, None]
    )
    assert_allclose(m.to_measured(ideal), expected, rtol=0, atol=1e-12)
    assert_allclose(m.to_ideal(expected), ideal, rtol=0, atol=1e-10)


def test_table_radius_is_exact_for_both_interpolations() -> None:
    for interp in ("linear", "cubic"):
        m = distortion_from_calibration(calibration=SEED, interpolation=interp)
        # r = 80 mm: dr = -3 um exactly (a knot): measured 79.997 along the ray.
        ideal = 80.0 * np.array([math.cos(1.0), math.sin(1.0)])
        assert_allclose(m.to_measured(ideal), ideal * 79.997 / 80, atol=1e-12)
        assert_allclose(m.to_ideal(ideal * 79.997 / 80), ideal, atol=1e-10)


@pytest.mark.parametrize("interpolation", ["linear", "cubic"])
@pytest.mark.parametrize("use", ["mean", "per_diagonal"])
def test_round_trip_over_the_format(interpolation: Any, use: Any) -> None:
    m = distortion_from_calibration(calibration=SEED, interpolation=interpolation, use=use)
    grid = format_grid(bounds_mm=SEED.format_bounds_from_ppa_mm(), samples=121)
    grid = np.vstack([grid, [[0.0, 0.0], [1e-9, 0.0]]])
    ideal = m.to_ideal(grid)
    assert np.max(np.abs(m.to_measured(ideal) - grid)) < 1e-9
    assert np.max(np.abs(m.to_ideal(m.to_measured(grid)) - grid)) < 1e-9
    assert np.max(np.abs(ideal - grid)) > 1e-3  # it did move the points (several um)


def test_shapes_and_bad_points() -> None:
    m = _linear_mean()
    assert m.to_ideal([70.0, 0.0]).shape == (2,)
    assert m.to_ideal(np.zeros((0, 2))).shape == (0, 2)
    assert m.to_measured(np.zeros((5, 2))).shape == (5, 2)
    with pytest.raises(NonFiniteInput, match="xy"):
        m.to_ideal([[1.0, np.nan]])
    with pytest.raises(ShapeMismatch, match="xy"):
        m.to_measured(np.zeros((4, 3)))


# ----------------------------------------------------------------------------- per diagonal


def _azimuth(fid: str) -> float:
    x, y = np.array(LMK15["fiducials_mm"][fid]) - PPA
    return math.atan2(y, x)


def test_per_diagonal_by_hand() -> None:
    m = distortion_from_calibration(calibration=SEED, interpolation="linear", use="per_diagonal")
    th5, th6, th7, th8 = (_azimuth(k) for k in "5678")
    # Along a fiducial's own direction the row is used as it stands: at r = 80, row 5 = -7 um.
    # Halfway (in azimuth) between 5 and 7 the rows are averaged: (-7 + -3)/2 = -5 um.
    # At azimuth 0, between 8 (-45 deg) and 5 (+45 deg): t = (0 - th8)/(th5 - th8).
    # At azimuth pi, from 7 (+135 deg) across the cut to 6 (-135 deg): t = (pi - th7)/(th6 +
    # 2 pi - th7); rows 7 and 6 at r = 80 are -3 and 0 um.
    t0 = (0 - th8) / (th5 - th8)
    tpi = (math.pi - th7) / (th6 + 2 * math.pi - th7)
    cases = [
        (th5, -7.0),
        (th6, 0.0),
        ((th5 + th7) / 2, -5.0),
        (0.0, (1 - t0) * -2.0 + t0 * -7.0),
        (math.pi, (1 - tpi) * -3.0 + tpi * 0.0),
        (-math.pi, (1 - tpi) * -3.0 + tpi * 0.0),
    ]
    for theta, dr in cases:
        assert_allclose(m.dr_um(radius_mm=80.0, azimuth_rad=theta), dr, atol=1e-12)
        u = np.array([math.cos(theta), math.sin(theta)])
        assert_allclose(m.to_measured(80.0 * u), (80.0 + dr / 1000) * u, atol=1e-12)
        assert_allclose(m.to_ideal((80.0 + dr / 1000) * u), 80.0 * u, atol=1e-10)
    # Between radii too: at r = 70 towards fiducial 5, row 5 gives (-2 + -7)/2 = -4.5 um.
    assert_allclose(m.dr_um(radius_mm=70.0, azimuth_rad=th5), -4.5, atol=1e-12)


def test_max_abs_um_over_the_format() -> None:
    bounds = SEED.format_bounds_from_ppa_mm()
    # Mean row, linear: |dr| peaks at 3 um (80 mm: -3; 120 mm and beyond: +3 with a flat end).
    assert _linear_mean().max_abs_um(bounds_mm=bounds) == pytest.approx(3.0, abs=1e-9)
    # Per diagonal: the corner towards fiducial 5 at r = |(110.024, 110.016)| = 155.59 mm,
    # beyond the table: row 5 continues 5 + 0.2 (r - 140) um, row 7 3 + 0.05 (r - 140) um,
    # mixed by the (tiny) azimuth offset of the corner from fiducial 5's direction.
    m = distortion_from_calibration(calibration=SEED, interpolation="linear", use="per_diagonal")
    corner = np.array([bounds[2], bounds[3]])
    r = float(np.hypot(*corner))
    t = (math.atan2(corner[1], corner[0]) - _azimuth("5")) / (_azimuth("7") - _azimuth("5"))
    expected = (1 - t) * (5 + 0.2 * (r - 140)) + t * (3 + 0.05 * (r - 140))
    assert m.max_abs_um(bounds_mm=bounds) == pytest.approx(expected, abs=1e-9)
    assert NoDistortion().max_abs_um(bounds_mm=bounds) == 0.0


# ----------------------------------------------------------------------------- polynomial


def test_polynomial_fit_reproduces_known_coefficients() -> None:
    k1, k2, k3 = -1.2e-8, 1.7e-12, -5.0e-17
    dr_um = 1000 * (k1 * R**3 + k2 * R**5 + k3 * R**7)
    fit = fit_odd_polynomial(radius_mm=R, distortion_um=dr_um)
    assert_allclose([fit.k1, fit.k2, fit.k3], [k1, k2, k3], rtol=1e-9)
    assert fit.k0 == 0.0
    assert np.max(np.abs(fit.residuals_um)) < 1e-10
    assert fit.dof == 7 - 3
    # With the linear term too (a change of f by k0 f).
    k0 = 2e-5
    fit0 = fit_odd_polynomial(radius_mm=R, distortion_um=dr_um + 1000 * k0 * R, include_k0=True)
    assert_allclose([fit0.k0, fit0.k1, fit0.k2, fit0.k3], [k0, k1, k2, k3], rtol=1e-8)
    assert fit0.dof == 3


def test_polynomial_fit_residuals_on_the_seed_table() -> None:
    fit = fit_odd_polynomial(radius_mm=R, distortion_um=MEAN)
    # Independent: plain least squares on the unscaled columns r^3, r^5, r^7 (um).
    a = np.column_stack([R**3, R**5, R**7])
    c = np.linalg.lstsq(a, MEAN, rcond=None)[0]
    assert_allclose([fit.k1, fit.k2, fit.k3], c / 1000, rtol=1e-6)
    assert_allclose(fit.residuals_um, MEAN - a @ c, atol=1e-6)
    assert_allclose(a.T @ fit.residuals_um / np.linalg.norm(a, axis=0), 0.0, atol=1e-9)
    assert fit.rms_um == pytest.approx(float(np.sqrt(np.mean((MEAN - a @ c) ** 2))), rel=1e-6)
    assert fit.max_abs_residual_um == pytest.approx(np.max(np.abs(MEAN - a @ c)), rel=1e-6)
    # The seed's mean row is rounded to 1 um and wavy: an RMS near 1 um, none above 2 um.
    assert 0.5 < fit.rms_um < 1.5
    assert fit.max_abs_residual_um < 2.0
    # The fitted model is a usable distortion model.
    g = format_grid(bounds_mm=SEED.format_bounds_from_ppa_mm(), samples=31)
    assert np.max(np.abs(fit.model.to_measured(fit.model.to_ideal(g)) - g)) < 1e-9


def test_polynomial_fit_needs_enough_radii() -> None:
    with pytest.raises(TooFewPoints, match="radius_mm"):
        fit_odd_polynomial(radius_mm=[0, 20, 40], distortion_um=[0, 1, 1])
    with pytest.raises(ShapeMismatch, match="distortion_um"):
        fit_odd_polynomial(radius_mm=R, distortion_um=MEAN[:-1])


# ----------------------------------------------------------------------------- Brown vs OpenCV

F_DIG = 35.0
CV = {"k1": -0.12, "k2": 0.05, "p1": 1.0e-3, "p2": -5.0e-4, "k3": -0.01}


def _opencv_dist() -> np.ndarray:
    return np.array([CV["k1"], CV["k2"], CV["p1"], CV["p2"], CV["k3"]])


def _sensor_grid() -> np.ndarray:
    return format_grid(bounds_mm=(-18.0, -12.0, 18.0, 12.0), samples=25)


def test_brown_to_measured_matches_opencv_project_points() -> None:
    # OpenCV works on normalised coordinates (x/f, y/f) with y DOWN. An ideal image point
    # (x, y) (mm, y up, relative to the PPA) is the ray (x, -y, f) in OpenCV's camera frame;
    # with K = diag(f, f, 1) OpenCV returns (u, v) = f * distorted normalised coordinates,
    # i.e. our measured point is (u, -v). Coefficients: k_i scale by f^(2i); the y flip makes
    # our p1 = p2_cv / f and our p2 = -p1_cv / f.
    model = BrownDistortion.from_opencv(focal_mm=F_DIG, **CV)
    assert model.k1 == pytest.approx(CV["k1"] / F_DIG**2)
    assert model.p1 == pytest.approx(CV["p2"] / F_DIG)
    assert model.p2 == pytest.approx(-CV["p1"] / F_DIG)
    ideal = _sensor_grid()
    obj = np.column_stack([ideal[:, 0], -ideal[:, 1], np.full(len(ideal), F_DIG)])
    k = np.diag([F_DIG, F_DIG, 1.0])
    uv, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k, _opencv_dist())
    uv = uv.reshape(-1, 2)
    measured_cv = np.column_stack([uv[:, 0], -uv[:, 1]])
    assert_allclose(model.to_measured(ideal), measured_cv, rtol=0, atol=1e-10)
    assert np.max(np.abs(measured_cv - ideal)) > 0.5  # a strong lens: up to ~1 mm


def test_brown_to_ideal_matches_opencv_undistort_points() -> None:
    model = BrownDistortion.from_opencv(focal_mm=F_DIG, **CV)
    measured = _sensor_grid()
    src = np.column_stack([measured[:, 0], -measured[:, 1]]).reshape(-1, 1, 2)
    k = np.diag([F_DIG, F_DIG, 1.0])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-14)
    und = cv2.undistortPoints(src, k, _opencv_dist(), criteria=crit).reshape(-1, 2)
    ideal_cv = np.column_stack([und[:, 0] * F_DIG, -und[:, 1] * F_DIG])
    ideal = model.to_ideal(measured)
    assert_allclose(ideal, ideal_cv, rtol=0, atol=1e-8)
    assert_allclose(model.to_measured(ideal), measured, rtol=0, atol=1e-9)


def test_brown_opencv_conversion_round_trips() -> None:
    model = BrownDistortion.from_opencv(focal_mm=F_DIG, **CV)
    k1, k2, p1, p2, k3 = model.to_opencv(focal_mm=F_DIG)
    assert_allclose([k1, k2, p1, p2, k3], [CV[n] for n in ("k1", "k2", "p1", "p2", "k3")])


def test_decentring_term_order_by_hand() -> None:
    # Fryer & Brown: dx = p1 (r^2 + 2 x^2) + 2 p2 x y, dy = 2 p1 x y + p2 (r^2 + 2 y^2).
    m = BrownDistortion(p1=1e-6, p2=-2e-6)
    x, y = 30.0, 40.0
    r2 = x * x + y * y
    dx = 1e-6 * (r2 + 2 * x * x) + 2 * -2e-6 * x * y
    dy = 2 * 1e-6 * x * y + -2e-6 * (r2 + 2 * y * y)
    assert_allclose(m.to_measured([x, y]), [x + dx, y + dy], atol=1e-13)


@given(
    k1=st.floats(-1e-4, 1e-4),  # up to ~1 mm at the corner of a 36 x 24 mm sensor
    k2=st.floats(-1e-7, 1e-7),
    k3=st.floats(-1e-10, 1e-10),
    p1=st.floats(-1e-5, 1e-5),
    p2=st.floats(-1e-5, 1e-5),
    seed=st.integers(0, 2**32 - 1),
)
def test_brown_round_trip_property(
    k1: float, k2: float, k3: float, p1: float, p2: float, seed: int
) -> None:
    m = BrownDistortion(k1=k1, k2=k2, k3=k3, p1=p1, p2=p2)
    pts = np.random.default_rng(seed).uniform([-18, -12], [18, 12], size=(200, 2))
    assert np.max(np.abs(m.to_measured(m.to_ideal(pts)) - pts)) < 1e-9
    assert np.max(np.abs(m.to_ideal(m.to_measured(pts)) - pts)) < 1e-9


def test_brown_beyond_the_fold_is_refused() -> None:
    # x (1 + k1 r^2) with k1 < 0 turns back at r = 1/sqrt(-3 k1) = 10 mm (measured 6.67 mm).
    m = BrownDistortion(k1=-1 / 300)
    assert_allclose(m.to_measured(m.to_ideal([[5.0, 0.0]])), [[5.0, 0.0]], atol=1e-12)
    with pytest.raises(NoConvergence, match="point 1"):
        m.to_ideal([[1.0, 0.0], [8.0, 0.0]])


def test_digital_calibration_model() -> None:
    c = CameraCalibration.from_dict(DIGITAL)
    m = distortion_from_calibration(calibration=c, interpolation=None)
    assert isinstance(m, BrownDistortion)
    assert (m.k1, m.k2, m.k3, m.p1, m.p2) == (-1.5e-6, 2.0e-10, 0.0, 1e-7, -2e-7)
    g = format_grid(bounds_mm=c.format_bounds_from_ppa_mm(), samples=41)
    assert np.max(np.abs(m.to_measured(m.to_ideal(g)) - g)) < 1e-9


# ----------------------------------------------------------------------------- choices, errors


def test_interpolation_must_be_chosen_for_a_table() -> None:
    with pytest.raises(ShapeMismatch, match="interpolation"):
        distortion_from_calibration(calibration=SEED, interpolation=None)
    with pytest.raises(ShapeMismatch, match="interpolation"):
        RadialTableDistortion.symmetric(
            radius_mm=R,
            distortion_um=MEAN,
            interpolation="quadratic",  # type: ignore[arg-type]
        )
    with pytest.raises(TooFewPoints, match="cubic"):
        RadialTableDistortion.symmetric(
            radius_mm=[20, 40], distortion_um=[1, 1], interpolation="cubic"
        )


def test_mean_row_is_required_for_mean_use() -> None:
    d = copy.deepcopy(LMK15)
    del d["radial_distortion"]["distortion_um"]["průměr"]
    c = CameraCalibration.from_dict(d)
    with pytest.raises(CalibrationError, match="no mean row"):
        distortion_from_calibration(calibration=c, interpolation="linear", use="mean")
    m = distortion_from_calibration(calibration=c, interpolation="linear", use="per_diagonal")
    assert isinstance(m, RadialTableDistortion)


def test_no_distortion_and_steep_tables() -> None:
    d = copy.deepcopy(LMK15)
    del d["radial_distortion"]
    m = distortion_from_calibration(calibration=CameraCalibration.from_dict(d), interpolation=None)
    assert isinstance(m, NoDistortion)
    assert_allclose(m.to_ideal([[1.0, 2.0]]), [[1.0, 2.0]])
    with pytest.raises(DegenerateConfiguration, match="slope"):
        RadialTableDistortion.symmetric(
            radius_mm=[0, 1, 2], distortion_um=[0, 600, 0], interpolation="linear"
        )
    with pytest.raises(ShapeMismatch, match="radius_mm"):
        RadialTableDistortion.symmetric(
            radius_mm=[0, 20, 20], distortion_um=[0, 1, 1], interpolation="linear"
        )


def test_table_without_zero_radius_starts_at_the_origin() -> None:
    t = RadialTableDistortion.symmetric(
        radius_mm=[20, 40], distortion_um=[2, 4], interpolation="linear"
    )
    assert_allclose(t.dr_um(radius_mm=[0.0, 10.0, 30.0]), [0.0, 1.0, 3.0], atol=1e-12)
