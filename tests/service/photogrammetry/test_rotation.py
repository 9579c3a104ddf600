"""Rotation convention (CONVENTIONS.md, Rotation), against scipy and pycolmap as references."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from service.photogrammetry.errors import DegenerateConfiguration, NonFiniteInput, ShapeMismatch
from service.photogrammetry.rotation import (
    angles_from_matrix,
    cam_from_world_from_rotation,
    from_radians,
    rotation_derivatives,
    rotation_from_cam_from_world,
    rotation_matrix,
    to_radians,
)

angle = st.floats(-np.pi, np.pi, allow_nan=False)
tilt = st.floats(-1.5, 1.5, allow_nan=False)  # phi away from +-90 deg


def test_elements_are_the_seeds() -> None:
    om, ph, ka = 0.3, -0.2, 1.1
    R = rotation_matrix(om, ph, ka)
    so, co, sp, cp, sk, ck = (
        np.sin(om),
        np.cos(om),
        np.sin(ph),
        np.cos(ph),
        np.sin(ka),
        np.cos(ka),
    )
    seed = np.array(
        [
            [cp * ck, -cp * sk, sp],
            [co * sk + so * sp * ck, co * ck - so * sp * sk, -so * cp],
            [so * sk - co * sp * ck, so * ck + co * sp * sk, co * cp],
        ]
    )
    assert_allclose(R, seed, atol=1e-15)


@given(angle, tilt, angle)
def test_matches_scipy_intrinsic_xyz(om: float, ph: float, ka: float) -> None:
    # R = Rx(omega) Ry(phi) Rz(kappa) is scipy's intrinsic "XYZ" sequence.
    ref = Rotation.from_euler("XYZ", [om, ph, ka]).as_matrix()
    assert_allclose(rotation_matrix(om, ph, ka), ref, atol=1e-13)


@given(angle, tilt, angle)
def test_angles_round_trip(om: float, ph: float, ka: float) -> None:
    R = rotation_matrix(om, ph, ka)
    back = rotation_matrix(*angles_from_matrix(R))
    assert_allclose(back, R, atol=1e-12)
    o2, p2, k2 = angles_from_matrix(R)
    assert_allclose(p2, ph, atol=1e-9)
    assert_allclose(np.angle(np.exp(1j * (o2 - om))), 0.0, atol=1e-9)
    assert_allclose(np.angle(np.exp(1j * (k2 - ka))), 0.0, atol=1e-9)


def test_vectorised_shapes() -> None:
    om = np.linspace(-1, 1, 12).reshape(3, 4)
    R = rotation_matrix(om, 0.1, -om)
    assert R.shape == (3, 4, 3, 3)
    o, p, k = angles_from_matrix(R)
    assert_allclose(o, om, atol=1e-12)
    assert_allclose(k, -om, atol=1e-12)
    assert_allclose(p, 0.1, atol=1e-12)


def test_nadir_is_identity_and_positive_rotation_is_counter_clockwise() -> None:
    assert_allclose(rotation_matrix(0, 0, 0), np.eye(3))
    # Positive kappa turns the image x axis towards +Y (counter-clockwise seen from +Z).
    R = rotation_matrix(0, 0, np.pi / 2)
    assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # Positive omega turns y towards +Z, positive phi turns z towards +X.
    assert_allclose(rotation_matrix(np.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    assert_allclose(rotation_matrix(0, np.pi / 2, 0) @ [0, 0, 1], [1, 0, 0], atol=1e-15)


def test_gimbal_lock_raises() -> None:
    R = rotation_matrix(0.2, np.pi / 2, 0.1)
    with pytest.raises(DegenerateConfiguration, match="gimbal lock"):
        angles_from_matrix(R)
    Rs = rotation_matrix([0.0, 0.1], [0.0, -np.pi / 2], [0.0, 0.0])
    with pytest.raises(DegenerateConfiguration, match=r"index \(1,\)"):
        angles_from_matrix(Rs)


def test_not_a_rotation_raises() -> None:
    with pytest.raises(ShapeMismatch, match="proper rotation"):
        angles_from_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ShapeMismatch, match="expected shape"):
        angles_from_matrix(np.eye(2))
    with pytest.raises(NonFiniteInput, match="omega"):
        rotation_matrix(np.nan, 0, 0)


def test_angle_units() -> None:
    assert_allclose(to_radians(400.0, "gon"), 2 * np.pi)
    assert_allclose(to_radians(180.0, "deg"), np.pi)
    assert_allclose(from_radians(np.pi / 2, "gon"), 100.0)
    assert_allclose(from_radians(to_radians([12.3456, -7.0], "gon"), "deg"), [11.11104, -6.3])
    with pytest.raises(ShapeMismatch, match="unit"):
        to_radians(1.0, "grad")  # type: ignore[arg-type]


def test_derivatives_by_finite_differences() -> None:
    a = np.array([0.12, -0.31, 2.2])
    d = rotation_derivatives(*a)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd = (rotation_matrix(*(a + e)) - rotation_matrix(*(a - e))) / (2 * h)
        assert_allclose(d[i], fd, atol=1e-9)


@given(angle, st.floats(-0.4, 0.4), angle)
def test_colmap_round_trip(om: float, ph: float, ka: float) -> None:
    R = rotation_matrix(om, ph, ka)
    assert_allclose(rotation_from_cam_from_world(cam_from_world_from_rotation(R)), R, atol=1e-13)


def test_colmap_camera_sees_what_collinearity_sees() -> None:
    """A pycolmap camera with our pose projects a point where the collinearity equations do."""
    from service.photogrammetry.collinearity import project

    R = rotation_matrix(0.03, -0.05, 0.7)
    C = np.array([1000.0, 2000.0, 1500.0])
    X = np.array([[1100.0, 1900.0, 200.0], [900.0, 2150.0, 250.0]])
    f_mm, pixel_mm, size = 152.0, 0.012, 20000
    R_cw = cam_from_world_from_rotation(R)
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw), -R_cw @ C)
    cam_xyz = np.array([pose * x for x in X])
    assert np.all(cam_xyz[:, 2] > 0)  # in front of COLMAP's camera (z forward)
    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE",
        width=size,
        height=size,
        params=[f_mm / pixel_mm, size / 2, size / 2],
    )
    px = camera.img_from_cam(cam_xyz)
    mm = project(object_xyz=X, position=C, rotation=R, focal_mm=f_mm)
    # CONVENTIONS.md (digital camera): x' = (col - w/2) * pixel, y' = (h/2 - row) * pixel.
    expected = np.column_stack([(px[:, 0] - size / 2) * pixel_mm, (size / 2 - px[:, 1]) * pixel_mm])
    assert_allclose(mm, expected, atol=1e-9)


def test_poses_from_cam_from_world_are_pycolmaps_projection_centres() -> None:
    """C = -R_cw^T t is where pycolmap's pose puts the camera (Rigid3d.inverse's
    translation), and R is rotation_from_cam_from_world's."""
    from service.photogrammetry.rotation import poses_from_cam_from_world

    R = np.stack([rotation_matrix(0.03, -0.05, 0.7), rotation_matrix(-0.2, 0.1, 2.5)])
    C = np.array([[1000.0, 2000.0, 1500.0], [-40.0, 7.0, 900.0]])
    R_cw = cam_from_world_from_rotation(R)
    t = -np.einsum("kij,kj->ki", R_cw, C)
    C_out, R_out = poses_from_cam_from_world(R_cw, t)
    assert_allclose(C_out, C, atol=1e-9)
    assert_allclose(R_out, R, atol=1e-13)
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw[1]), t[1])
    assert_allclose(C_out[1], pose.inverse().translation, atol=1e-9)
    with pytest.raises(ShapeMismatch):
        poses_from_cam_from_world(R_cw, t[:1])
    with pytest.raises(NonFiniteInput):
        poses_from_cam_from_world(R_cw, np.full((2, 3), np.nan))
