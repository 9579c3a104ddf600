"""COLMAP's camera models against ours (service.photogrammetry.colmap_camera), with pycolmap's
own projection (``Camera.img_from_cam`` / ``cam_from_img``, through workers.colmap.types) as the
reference: the refined camera of a camera without a protocol enters the adjustment through
this conversion, so it must agree with COLMAP across the whole frame.

Tolerances: 1e-9 px for the closed-form projection, 1e-6 px for anything through an iterative
inverse (ours: Newton to 1e-10 mm; pycolmap's: its own iteration, good to about 1e-8 px on
these strong distortions), far below SIFT's 0.1-0.3 px.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from service.photogrammetry.calibration import CameraCalibration
from service.photogrammetry.colmap_camera import (
    calibration_from_colmap,
    colmap_cam_from_img,
    colmap_img_from_cam,
    colmap_params_from_calibration,
)
from service.photogrammetry.distortion import distortion_from_calibration
from service.photogrammetry.errors import ShapeMismatch
from service.photogrammetry.interior import InteriorOrientation
from workers.colmap.types import (
    ColmapCamera,
    camera_cam_from_img,
    camera_img_from_cam,
    colmap_versions,
)

W, H = 1200, 900
PIX_MM = 0.0052  # 6.24 x 4.68 mm sensor


def _base() -> CameraCalibration:
    return CameraCalibration(
        name="EXIF camera",
        kind="digital",
        focal_mm=4.7,
        principal_point_mm=(0.0, 0.0),
        pixel_size_um=PIX_MM * 1000,
        sensor_px=(W, H),
        approximate=("focal_mm", "principal_point_mm", "radial_distortion", "decentring"),
    )


def _params(model: str, rng: np.random.Generator) -> tuple[float, ...]:
    """Strong barrel distortion (about 30-60 px at the corner), a shifted centre, and for
    OPENCV decentring and unequal focal lengths."""
    f = 900.0 * rng.uniform(0.97, 1.03)
    cx, cy = W / 2 + rng.uniform(-8, 8), H / 2 + rng.uniform(-8, 8)
    k1, k2 = rng.uniform(-0.12, -0.06), rng.uniform(0.0, 0.03)
    if model == "SIMPLE_RADIAL":
        return (f, cx, cy, k1)
    if model == "RADIAL":
        return (f, cx, cy, k1, k2)
    p1, p2 = rng.uniform(-1e-3, 1e-3, 2)
    return (f, f * (1 + rng.uniform(-2e-5, 2e-5)), cx, cy, k1, k2, p1, p2)


def _frame_pixels(n: int = 25) -> np.ndarray:
    g = np.meshgrid(np.linspace(0, W, n), np.linspace(0, H, n))
    return np.column_stack([g[0].ravel(), g[1].ravel()])


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "RADIAL", "OPENCV"])
def test_conversion_agrees_with_pycolmap_across_the_frame(model: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    params = _params(model, rng)
    cam = ColmapCamera(model=model, width=W, height=H, params=params)
    px = _frame_pixels()
    uv_ref = camera_cam_from_img(cam, px)  # pycolmap
    # the closed-form projection and its inverse are COLMAP's
    np.testing.assert_allclose(
        colmap_img_from_cam(model=model, params=params, uv=uv_ref),
        camera_img_from_cam(cam, uv_ref),
        atol=1e-9,
    )
    np.testing.assert_allclose(
        colmap_cam_from_img(model=model, params=params, pixels=px) * params[0],
        uv_ref * params[0],
        atol=1e-6,
    )
    conv = calibration_from_colmap(model=model, params=params, width=W, height=H, base=_base())
    cal = conv.calibration
    assert cal.approximate == _base().approximate
    assert cal.pixel_size_um == pytest.approx(PIX_MM * 1000)
    io = InteriorOrientation.digital(
        width=W,
        height=H,
        pixel_size_mm=PIX_MM,
        principal_point_mm=cal.principal_point_mm,
        distortion=distortion_from_calibration(calibration=cal, interpolation=None),
    )
    f_px = cal.focal_mm / PIX_MM
    # pixels -> ideal image mm (ours) against pycolmap's normalised rays, in pixels
    ideal = io.pixel_to_ideal_mm(px) - np.asarray(cal.principal_point_mm)
    ours_uv = np.column_stack([ideal[:, 0], -ideal[:, 1]]) / cal.focal_mm
    # ideal rays -> pixels (ours) against pycolmap's projection
    back = io.ideal_mm_to_pixel(
        np.column_stack([uv_ref[:, 0], -uv_ref[:, 1]]) * cal.focal_mm
        + np.asarray(cal.principal_point_mm)
    )
    if model == "OPENCV":
        # our model has one focal length f = sqrt(fx fy): the affinity (fy/fx - 1 < 2e-5) is
        # left out, and max_error_px is what that costs: (fx - f) u_d, (fy - f) v_d
        fx, fy, cx, cy = params[:4]
        assert conv.aspect == pytest.approx(fy / fx, rel=1e-12)
        f = np.sqrt(fx * fy)
        d = np.hypot((fx - f) * (px[:, 0] - cx) / fx, (fy - f) * (px[:, 1] - cy) / fy)
        assert 0 < conv.max_error_px == pytest.approx(d.max(), rel=1e-3)
        tol = conv.max_error_px * 1.01 + 1e-6
    else:
        assert conv.aspect == 1.0
        assert conv.max_error_px < 1e-8
        tol = 1e-6
    assert np.abs((ours_uv - uv_ref) * f_px).max() < tol
    assert np.abs(back - camera_img_from_cam(cam, uv_ref)).max() < tol


def test_distortion_is_strong_and_kept() -> None:
    """The test above is not trivial: the frame's corners move by tens of pixels, and our
    Brown coefficients reproduce COLMAP's radial shift there."""
    rng = np.random.default_rng(5)
    params = _params("RADIAL", rng)
    cam = ColmapCamera(model="RADIAL", width=W, height=H, params=params)
    corner = np.array([[0.5, 0.5]])
    uv = camera_cam_from_img(cam, corner)
    pinhole = uv * params[0] + np.array(params[1:3])
    shift = float(np.hypot(*(pinhole - corner)[0]))
    assert 25.0 < shift < 150.0
    cal = calibration_from_colmap(
        model="RADIAL", params=params, width=W, height=H, base=_base()
    ).calibration
    assert cal.radial_distortion is not None
    assert cal.radial_distortion.k1 == pytest.approx(params[3] / cal.focal_mm**2, rel=1e-12)
    assert cal.decentring is None


@pytest.mark.parametrize(
    "model", ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"]
)
def test_start_parameters_round_trip(model: str) -> None:
    """colmap_params_from_calibration then calibration_from_colmap gives the camera back."""
    base = _base()
    params = colmap_params_from_calibration(calibration=base, model=model)  # type: ignore[arg-type]
    ColmapCamera(model=model, width=W, height=H, params=params)  # pycolmap accepts them
    back = calibration_from_colmap(model=model, params=params, width=W, height=H, base=base)
    assert back.calibration.focal_mm == pytest.approx(base.focal_mm, rel=1e-14)
    np.testing.assert_allclose(back.calibration.principal_point_mm, (0.0, 0.0), atol=1e-12)


def test_bad_conversions_are_named() -> None:
    with pytest.raises(ShapeMismatch, match="RADIAL needs 5"):
        calibration_from_colmap(model="RADIAL", params=(1.0, 2.0), width=W, height=H, base=_base())
    with pytest.raises(ShapeMismatch, match="model: must be one of"):
        calibration_from_colmap(model="FOV", params=(1.0,), width=W, height=H, base=_base())
    with pytest.raises(ShapeMismatch, match="1000 x 900 px"):
        calibration_from_colmap(
            model="SIMPLE_RADIAL",
            params=(900.0, 500.0, 450.0, 0.0),
            width=1000,
            height=900,
            base=_base(),
        )


def test_versions() -> None:
    v = colmap_versions()
    assert v["pycolmap"] == pycolmap.__version__
    assert "COLMAP" in v["colmap"]
