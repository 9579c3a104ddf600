"""The per-image interior orientation (fit, orientation, feature mask), on synthetic scans with
known truth (tests/service/photogrammetry/scans.py)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from service.photogrammetry.distortion import BrownDistortion, RadialTableDistortion
from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.fiducials import detect_fiducials
from service.photogrammetry.interior import InteriorOrientation, feature_mask, fit_interior
from service.synthetic.scan import scan_geometry

# The seed's LMK 15 no. 263790 A protocol: fiducials and PPA (service/formats/data).
from tests.lmk15 import LMK, PPA
from tests.service.photogrammetry.scans import DOT, JpegReader, errors_px, make_scan, truth_px

# Seed, "Radiální zkreslení", the mean row ("průměr"): r (mm), dr (um).
RADII = [0, 20, 40, 60, 80, 100, 120, 140]
MEAN_UM = [0, 1, 1, 0, -3, -1, 3, 3]


# ----------------------------------------------------------------------------- the fit


def _hat(px: np.ndarray) -> np.ndarray:
    A = np.column_stack([np.ones(len(px)), px])
    return A @ np.linalg.solve(A.T @ A, A.T)


def test_affine_residuals_are_the_detection_errors_seen_by_the_fit() -> None:
    reader, P = make_scan(0.12, seed=9)
    det = detect_fiducials(JpegReader(reader), fiducials_mm=LMK, mark=DOT, pixel_size_mm=0.12)
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    assert fit.rejected == ()
    assert fit.dof == 10
    px = fit.marks_px
    e = errors_px(det, P)  # in the order of LMK, which is fit.names
    F = np.linalg.inv(P)
    # mm_i = F(truth_i) = F(px_i) - L e_i exactly (the truth is affine), so the least-squares
    # residuals are -(I - H) L e with H the hat matrix of the regression on (1, col, row).
    expect = -(np.eye(8) - _hat(px)) @ (e @ F[:2, :2].T)
    assert_allclose(fit.residuals_mm, expect, atol=1e-9)
    # sigma0 (px) against the RMS of the true errors: same noise, chi-square spread (dof 10).
    ratio = fit.sigma0_mm / 0.12 / np.sqrt(np.mean(e**2))
    assert 0.5 < ratio < 1.6
    assert fit.rms_px == pytest.approx(fit.rms_mm / 0.12, rel=2e-3)


def test_fit_statistics_monte_carlo() -> None:
    """200 scans' worth of marks with 0.2 px Gaussian noise: sigma0 and the normalised
    residuals follow their distributions (E[sigma0^2] = sigma^2, E[w^2] = 2 per mark)."""
    rng = np.random.default_rng(10)
    P = scan_geometry(
        shape=(2000, 2000), pixel_size_mm=0.12, rotation_deg=0.3, scale=(0.9995, 0.999)
    )
    t = truth_px(P)
    s0, w2 = [], []
    noise = rng.normal(0, 0.2, (200, 8, 2))
    for k in range(200):
        marks = {m: t[m] + noise[k, i] for i, m in enumerate(LMK)}
        fit = fit_interior(marks_px=marks, fiducials_mm=LMK, threshold_mm=None)
        s0.append(fit.sigma0_mm)
        w2.append(np.mean((fit.normalized * fit.sigma0_mm / (0.2 * 0.12)) ** 2))
    ratio = np.mean(np.square(s0)) / (0.2 * 0.12) ** 2
    assert abs(ratio - 1) < 3 * np.sqrt(2 / (200 * 10))
    # With the true sigma, w_i^2 ~ chi-square(2) for each mark, mean 2.
    assert abs(np.mean(w2) - 2) < 0.15


def test_displaced_mark_is_rejected_and_named() -> None:
    reader, _ = make_scan(0.12, seed=11, displace_mm={"6": (0.028, -0.028)})  # 40 um
    det = detect_fiducials(JpegReader(reader), fiducials_mm=LMK, mark=DOT)
    assert sorted(det) == sorted(LMK)
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    assert fit.rejected == ("6",)
    assert "6" not in fit.used
    assert len(fit.used) == 7
    i6 = fit.names.index("6")
    assert np.hypot(*fit.residuals_mm[i6]) == pytest.approx(0.040, abs=0.008)
    assert fit.rms_mm < 0.006
    assert fit.to_dict()["marks"]["6"]["status"] == "rejected"
    # The same with the 3-sigma test against an a-priori sigma of 6 um (0.05 px).
    fit3 = fit_interior(
        marks_px=det, fiducials_mm=LMK, threshold_mm=None, k_sigma=3.0, sigma_mm=0.006
    )
    assert fit3.rejected == ("6",)
    # Without that mark nothing is rejected.
    clean = fit_interior(marks_px={k: v for k, v in det.items() if k != "6"}, fiducials_mm=LMK)
    assert clean.rejected == ()


def test_four_marks_cannot_tell_which_is_wrong() -> None:
    P = scan_geometry(shape=(2000, 2000), pixel_size_mm=0.12)
    t = truth_px(P, ["5", "6", "7", "8"])
    t["5"] = t["5"] + [0.5, 0.0]  # 60 um
    fit = fit_interior(marks_px=t, fiducials_mm=LMK)
    assert fit.rejected == ()
    assert fit.warnings
    assert "none rejected" in fit.warnings[0]


def test_given_marks_reproduce_the_scan_transform() -> None:
    for kind in ("affine", "projective"):
        P = scan_geometry(
            shape=(11000, 11000),
            pixel_size_mm=0.021,
            rotation_deg=-1.1,
            scale=(0.9993, 1.0004),
            offset_mm=(3.0, 2.0),
        )
        fit = fit_interior(marks_px=truth_px(P), fiducials_mm=LMK, kind=kind)  # type: ignore[arg-type]
        F = np.linalg.inv(P)
        assert_allclose(
            fit.film_from_pixel / fit.film_from_pixel[2, 2], F / F[2, 2], rtol=1e-9, atol=1e-12
        )
        assert fit.rms_mm < 1e-9


def test_fit_minimum_marks_and_bad_input() -> None:
    P = scan_geometry(shape=(2000, 2000), pixel_size_mm=0.12)
    t = truth_px(P)
    with pytest.raises(TooFewPoints, match=r"3 of 8 .*\(1, 2, 3\).*projective.*at least 4"):
        fit_interior(marks_px={k: t[k] for k in "123"}, fiducials_mm=LMK, kind="projective")
    with pytest.raises(TooFewPoints, match=r"similarity.*at least 2"):
        fit_interior(marks_px={"1": t["1"]}, fiducials_mm=LMK, kind="similarity")
    with pytest.raises(ShapeMismatch, match="9"):
        fit_interior(marks_px={**t, "9": (1.0, 2.0)}, fiducials_mm=LMK)
    with pytest.raises(NonFiniteInput):
        fit_interior(marks_px={**t, "1": (np.nan, 2.0)}, fiducials_mm=LMK)
    with pytest.raises(DegenerateConfiguration, match="marks 1, 2, 3"):
        fit_interior(  # three measured marks on one line
            marks_px={"1": (0.0, 0.0), "2": (10.0, 0.0), "3": (20.0, 0.0)},
            fiducials_mm={"1": (0, 0), "2": (1, 1), "3": (2, 5)},
        )


# ----------------------------------------------------------------------------- orientation


def _seed_distortion() -> RadialTableDistortion:
    return RadialTableDistortion.symmetric(
        radius_mm=RADII, distortion_um=MEAN_UM, interpolation="cubic"
    )


@settings(max_examples=40, deadline=None)
@given(
    angle=st.floats(-3, 3),
    sx=st.floats(0.998, 1.002),
    sy=st.floats(0.998, 1.002),
    pixel=st.floats(0.005, 0.12),
    kind=st.sampled_from(["affine", "projective"]),
    seed=st.integers(0, 2**31),
)
def test_round_trip_pixel_mm_pixel(
    angle: float, sx: float, sy: float, pixel: float, kind: str, seed: int
) -> None:
    n = int(240 / pixel)
    P = scan_geometry(shape=(n, n), pixel_size_mm=pixel, rotation_deg=angle, scale=(sx, sy))
    if kind == "projective":
        P = P.copy()
        P[2, :2] = [1e-8, -2e-8]
    io = InteriorOrientation(
        camera_kind="film",
        transform_kind=kind,
        film_from_pixel=np.linalg.inv(P),
        principal_point_mm=PPA,
        distortion=_seed_distortion(),
        image_size=(n, n),
    )
    rng = np.random.default_rng(seed)
    px = rng.uniform(0, n, (500, 2))
    mm = io.pixel_to_ideal_mm(px)
    assert_allclose(io.ideal_mm_to_pixel(mm), px, atol=1e-6, rtol=0)
    # Independent composition: OpenCV's homography, then the table correction about the PPA.
    film = cv2.perspectiveTransform(px[None], io.film_from_pixel)[0]
    expect = np.asarray(PPA) + _seed_distortion().to_ideal(film - PPA)
    assert_allclose(mm, expect, atol=1e-9)


def test_distortion_correction_is_applied_about_the_ppa() -> None:
    P = scan_geometry(shape=(2000, 2000), pixel_size_mm=0.12)
    io = InteriorOrientation(
        camera_kind="film",
        transform_kind="affine",
        film_from_pixel=np.linalg.inv(P),
        principal_point_mm=PPA,
        distortion=_seed_distortion(),
    )
    # A point 80 mm from the PPA along x: the table says dr(80) = -3 um (measured inside), so
    # the ideal point lies 3 um further out (to first order, the slope at 80 mm is small).
    film = np.array([[PPA[0] + 80.0, PPA[1]]])
    px = io.film_mm_to_pixel(film)
    ideal = io.pixel_to_ideal_mm(px)
    assert ideal[0, 0] - film[0, 0] == pytest.approx(0.003, abs=2e-4)
    assert ideal[0, 1] == pytest.approx(PPA[1], abs=1e-9)


def test_digital_camera() -> None:
    w, h, p = 6000, 4000, 0.0039
    dist = BrownDistortion(k1=-2e-5, p1=1e-6)
    io = InteriorOrientation.digital(
        width=w, height=h, pixel_size_mm=p, principal_point_mm=(0.01, -0.02), distortion=dist
    )
    px = np.array([[0.0, 0.0], [w / 2, h / 2], [w, h], [123.4, 3456.7]])
    film = io.pixel_to_film_mm(px)
    assert_allclose(film[:, 0], (px[:, 0] - w / 2) * p, atol=1e-12)
    assert_allclose(film[:, 1], (h / 2 - px[:, 1]) * p, atol=1e-12)
    rng = np.random.default_rng(12)
    q = rng.uniform([0, 0], [w, h], (1000, 2))
    assert_allclose(io.ideal_mm_to_pixel(io.pixel_to_ideal_mm(q)), q, atol=1e-6, rtol=0)
    assert io.mm_per_pixel == pytest.approx(p, rel=1e-12)


def test_serialisation_round_trip() -> None:
    reader, _ = make_scan(0.12, seed=13)
    det = detect_fiducials(reader, fiducials_mm=LMK, mark=DOT, pixel_size_mm=0.12)
    fit = fit_interior(marks_px=det, fiducials_mm=LMK)
    io = InteriorOrientation.from_fit(
        fit,
        principal_point_mm=PPA,
        distortion=_seed_distortion(),
        image_size=(reader.shape[1], reader.shape[0]),
    )
    back = InteriorOrientation.from_dict(
        json.loads(json.dumps(io.to_dict())), distortion=_seed_distortion()
    )
    assert np.array_equal(back.film_from_pixel, io.film_from_pixel)
    assert back.principal_point_mm == io.principal_point_mm
    assert back.image_size == io.image_size
    assert back.transform_kind == "affine"
    px = np.array([[10.0, 20.0], [1500.5, 999.25]])
    assert np.array_equal(back.pixel_to_ideal_mm(px), io.pixel_to_ideal_mm(px))
    report = json.loads(json.dumps(fit.to_dict()))
    assert set(report["marks"]) == set(LMK)
    assert report["kind"] == "affine"
    with pytest.raises(ShapeMismatch, match="keys"):
        InteriorOrientation.from_dict({"camera_kind": "film"})


# ----------------------------------------------------------------------------- mask


def test_feature_mask_hides_marks_and_border() -> None:
    reader, P = make_scan(0.12, seed=14)
    io = InteriorOrientation(
        camera_kind="film",
        transform_kind="affine",
        film_from_pixel=np.linalg.inv(P),
        image_size=(reader.shape[1], reader.shape[0]),
    )
    d = 4
    mask = feature_mask(
        interior=io, fiducials_mm=LMK, downscale=d, fiducial_radius_mm=3.0, margin_mm=2.0
    )
    assert mask.dtype == np.uint8
    assert mask.shape == (-(-reader.shape[0] // d),) * 2
    assert set(np.unique(mask)) == {0, 255}

    def at(x: float, y: float) -> int:
        c, r = (P @ [x, y, 1.0])[:2] / d
        return int(mask[int(r), int(c)])

    assert at(0, 0) == 255
    assert at(100, -100) == 255
    assert at(*LMK["3"]) == 0  # the mark's disc
    assert at(LMK["3"][0], LMK["3"][1] - 2.5) == 0
    assert at(LMK["3"][0] + 5, LMK["3"][1] - 3.5) == 255  # beside it, inside the area
    assert at(0, 109) == 0  # the hull (y ~ 110) shrunk by 2 mm
    assert at(0, 107) == 255
    assert at(0, -118) == 0  # the data strip
    # The kept area: the shrunk 220 mm square less the eight discs, in mask pixels.
    area = (219.99 - 4) ** 2 - 8 * np.pi * 9 + 5 * 0.5 * np.pi * 9  # half discs at the edges
    kept = np.count_nonzero(mask) * (0.12 * d) ** 2
    assert kept == pytest.approx(area, rel=0.02)


def test_feature_mask_digital_and_errors() -> None:
    io = InteriorOrientation.digital(width=400, height=300, pixel_size_mm=0.01)
    assert np.all(feature_mask(interior=io) == 255)
    area = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    m = feature_mask(interior=io, area_mm=area, margin_mm=0.0)
    assert np.count_nonzero(m) == 200 * 200
    with pytest.raises(DegenerateConfiguration, match="margin_mm"):
        feature_mask(interior=io, area_mm=area, margin_mm=1.5)
    with pytest.raises(ShapeMismatch, match="downscale"):
        feature_mask(interior=io, downscale=0)
