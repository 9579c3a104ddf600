"""Collinearity equations: known values, OpenCV's projectPoints, inverse, Jacobians."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from service.photogrammetry.collinearity import (
    image_rays,
    image_to_object,
    project,
    project_with_jacobians,
)
from service.photogrammetry.errors import DegenerateConfiguration, NonFiniteInput, ShapeMismatch
from service.photogrammetry.rotation import cam_from_world_from_rotation, rotation_matrix

F = 152.135


def test_nadir_known_values() -> None:
    # Camera 1000 m above a point 100 m east and 50 m north: x' = f dX / H, y' = f dY / H.
    xy = project(
        object_xyz=[100.0, 50.0, 0.0],
        position=[0, 0, 1000.0],
        rotation=np.eye(3),
        focal_mm=F,
        principal_point_mm=[0.015, 0.006],
    )
    assert_allclose(xy, [0.015 + F * 0.1, 0.006 + F * 0.05], rtol=1e-14)


def test_kappa_90_swaps_axes() -> None:
    R = rotation_matrix(0.0, 0.0, np.pi / 2)
    north = project(object_xyz=[0, 100.0, 0], position=[0, 0, 1000.0], rotation=R, focal_mm=F)
    east = project(object_xyz=[100.0, 0, 0], position=[0, 0, 1000.0], rotation=R, focal_mm=F)
    assert_allclose(north, [F * 0.1, 0.0], atol=1e-12)  # north appears on +x'
    assert_allclose(east, [0.0, -F * 0.1], atol=1e-12)  # east appears on -y'


def test_against_opencv_project_points() -> None:
    rng = np.random.default_rng(7)
    R = rotation_matrix(0.05, -0.08, 2.5)
    C = np.array([500.0, -300.0, 1200.0])
    X = rng.uniform([-200, -800, 0], [1200, 200, 150], (500, 3))
    mm = project(object_xyz=X, position=C, rotation=R, focal_mm=F, principal_point_mm=[0.2, -0.1])
    R_cw = cam_from_world_from_rotation(R)
    rvec, _ = cv2.Rodrigues(R_cw)
    tvec = -R_cw @ C
    # OpenCV camera in mm units with its y down: x_cv = x' - x0 ... y_cv = -(y' - y0).
    K = np.array([[F, 0, 0.2], [0, F, 0.1], [0, 0, 1.0]])
    uv, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    uv = uv[:, 0, :]
    assert_allclose(mm[:, 0], uv[:, 0], atol=1e-9)
    assert_allclose(mm[:, 1], -uv[:, 1], atol=1e-9)


def test_behind_the_camera_is_an_error() -> None:
    with pytest.raises(DegenerateConfiguration, match="index \\(1,\\)"):
        project(
            object_xyz=[[0, 0, 0], [0, 0, 2000.0]],
            position=[0, 0, 1000.0],
            rotation=np.eye(3),
            focal_mm=F,
        )
    out = project(
        object_xyz=[[0, 0, 2000.0]],
        position=[0, 0, 1000.0],
        rotation=np.eye(3),
        focal_mm=F,
        allow_behind=True,
    )
    assert np.all(np.isfinite(out))


def test_bad_input() -> None:
    with pytest.raises(ShapeMismatch, match="object_xyz"):
        project(object_xyz=[[0, 0]], position=[0, 0, 1.0], rotation=np.eye(3), focal_mm=F)
    with pytest.raises(NonFiniteInput, match="position"):
        project(object_xyz=[0, 0, 0], position=[np.nan, 0, 1.0], rotation=np.eye(3), focal_mm=F)
    with pytest.raises(ShapeMismatch, match="focal_mm"):
        project(object_xyz=[0, 0, 0], position=[0, 0, 1.0], rotation=np.eye(3), focal_mm=-1)
    with pytest.raises(ShapeMismatch, match="rotation"):
        project(object_xyz=[0, 0, 0], position=[0, 0, 1.0], rotation=np.eye(2), focal_mm=F)


@given(
    st.floats(-0.35, 0.35),
    st.floats(-0.35, 0.35),
    st.floats(-np.pi, np.pi),
    st.floats(-100.0, 100.0),
    st.floats(-100.0, 100.0),
    st.floats(-300.0, 300.0),
)
def test_forward_then_inverse_is_identity(
    om: float, ph: float, ka: float, x: float, y: float, z: float
) -> None:
    R = rotation_matrix(om, ph, ka)
    C = np.array([10.0, 20.0, 2000.0])
    X = np.array([[x, y, z]]) * [5, 5, 1]
    pp = np.array([0.015, 0.006])
    xy = project(object_xyz=X, position=C, rotation=R, focal_mm=F, principal_point_mm=pp)
    back = image_to_object(
        image_mm=xy, Z=X[:, 2], position=C, rotation=R, focal_mm=F, principal_point_mm=pp
    )
    assert_allclose(back, X, atol=1e-7)


def test_rays_point_at_the_object() -> None:
    R = rotation_matrix(0.1, 0.05, -1.0)
    C = np.array([0.0, 0.0, 800.0])
    X = np.array([[50.0, -30.0, 10.0], [-200.0, 100.0, -20.0]])
    xy = project(object_xyz=X, position=C, rotation=R, focal_mm=F)
    d = image_rays(image_mm=xy, rotation=R, focal_mm=F)
    expected = (X - C) / np.linalg.norm(X - C, axis=1, keepdims=True)
    assert_allclose(d, expected, atol=1e-12)


def test_inverse_errors() -> None:
    with pytest.raises(DegenerateConfiguration, match="behind"):
        image_to_object(
            image_mm=[0.0, 0.0], Z=2000.0, position=[0, 0, 1000.0], rotation=np.eye(3), focal_mm=F
        )
    R = rotation_matrix(np.pi / 2, 0, 0)  # looking horizontally
    with pytest.raises(DegenerateConfiguration, match="parallel"):
        image_to_object(image_mm=[1.0, 0.0], Z=0.0, position=[0, 0, 1000.0], rotation=R, focal_mm=F)


def test_jacobians_by_finite_differences() -> None:
    rng = np.random.default_rng(3)
    n = 50
    X = rng.uniform([-400, -400, 0], [400, 400, 200], (n, 3))
    C = rng.uniform([-50, -50, 1400], [50, 50, 1600], (n, 3))
    ang = rng.uniform([-0.2, -0.2, -np.pi], [0.2, 0.2, np.pi], (n, 3))
    f = rng.uniform(100, 160, n)
    pp = rng.normal(0, 0.05, (n, 2))
    J = project_with_jacobians(
        object_xyz=X, position=C, angles=ang, focal_mm=f, principal_point_mm=pp
    )

    def fwd(
        X: np.ndarray, C: np.ndarray, ang: np.ndarray, f: np.ndarray, pp: np.ndarray
    ) -> np.ndarray:
        return project(
            object_xyz=X,
            position=C,
            rotation=rotation_matrix(*ang.T),
            focal_mm=f,
            principal_point_mm=pp,
        )

    assert_allclose(J.image_mm, fwd(X, C, ang, f, pp), atol=1e-12)
    ext = np.concatenate([C, ang], axis=1)
    steps = [1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7]
    for k in range(6):
        e = np.zeros(6)
        e[k] = steps[k]
        p, m = ext + e, ext - e
        fd = (fwd(X, p[:, :3], p[:, 3:], f, pp) - fwd(X, m[:, :3], m[:, 3:], f, pp)) / (2 * e[k])
        assert_allclose(J.d_exterior[:, :, k], fd, rtol=1e-6, atol=1e-9)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-4
        fd = (fwd(X + e, C, ang, f, pp) - fwd(X - e, C, ang, f, pp)) / 2e-4
        assert_allclose(J.d_point[:, :, k], fd, rtol=1e-6, atol=1e-9)
    fd_f = (fwd(X, C, ang, f + 1e-5, pp) - fwd(X, C, ang, f - 1e-5, pp)) / 2e-5
    assert_allclose(J.d_interior[:, :, 0], fd_f, rtol=1e-6, atol=1e-9)
    assert_allclose(J.d_interior[:, :, 1:], np.broadcast_to(np.eye(2), (n, 2, 2)))
    # The point and the centre enter as a difference.
    assert_allclose(J.d_exterior[:, :, :3], -J.d_point)
