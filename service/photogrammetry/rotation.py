"""Rotation matrices of omega-phi-kappa, angle units and the link to COLMAP's poses.

The convention is CONVENTIONS.md, section "Rotation": ``R = Rx(omega) Ry(phi) Rz(kappa)``,
with the elements written out in the seed (lecture notes "Matematické základy
fotogrammetrie", section "Vlastnosti rotační matice")::

    m11 = cos phi cos kappa        m12 = -cos phi sin kappa       m13 = sin phi
    m21 = cos om sin ka + sin om sin phi cos ka    m22 = cos om cos ka - sin om sin phi sin ka
    m23 = -sin om cos phi
    m31 = sin om sin ka - cos om sin phi cos ka    m32 = sin om cos ka + cos om sin phi sin ka
    m33 = cos om cos phi

``R`` maps image-space vectors to object space: ``X - X0 = lambda R (x - x0, y - y0, -f)``
(the omega-phi-kappa of PATB and Pix4D; Wolf's ``M`` is its transpose).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from ._validate import FloatArray, as_float_array
from .errors import DegenerateConfiguration, ShapeMismatch

__all__ = [
    "AngleUnit",
    "angles_from_matrix",
    "cam_from_world_from_rotation",
    "from_radians",
    "poses_from_cam_from_world",
    "rotation_derivatives",
    "rotation_from_cam_from_world",
    "rotation_matrix",
    "skew",
    "to_radians",
]

AngleUnit = Literal["rad", "deg", "gon"]

_PER_RADIAN: dict[str, float] = {"rad": 1.0, "deg": 180.0 / np.pi, "gon": 200.0 / np.pi}

#: Image space (x right, y up, z towards the viewer) <-> COLMAP camera (x right, y down, z forward).
_FLIP = np.diag([1.0, -1.0, -1.0])

#: |cos(phi)| below this is treated as gimbal lock by :func:`angles_from_matrix` (phi within
#: about 0.0006 deg of +-90 deg, where omega and kappa are no longer separable).
GIMBAL_LOCK_COS = 1e-5


def _unit_factor(unit: str) -> float:
    try:
        return _PER_RADIAN[unit]
    except KeyError:
        raise ShapeMismatch(f"unit: expected one of 'rad', 'deg', 'gon', got {unit!r}") from None


def to_radians(value: ArrayLike, unit: AngleUnit) -> FloatArray:
    """Convert angles in ``unit`` (``'rad'``, ``'deg'``, ``'gon'``: 400 gon a circle) to rad."""
    return as_float_array("value", value) / _unit_factor(unit)


def from_radians(value: ArrayLike, unit: AngleUnit) -> FloatArray:
    """Convert angles in radians to ``unit`` (``'rad'``, ``'deg'`` or ``'gon'``)."""
    return as_float_array("value", value) * _unit_factor(unit)


def rotation_matrix(omega: ArrayLike, phi: ArrayLike, kappa: ArrayLike) -> FloatArray:
    """Rotation matrix ``R = Rx(omega) Ry(phi) Rz(kappa)`` (image space -> object space).

    Parameters
    ----------
    omega, phi, kappa
        Angles in radians, scalars or broadcastable arrays of shape ``S``.

    Returns
    -------
    ndarray, shape ``S + (3, 3)``

    Notes
    -----
    Elements as in the seed, section "Vlastnosti rotační matice" (CONVENTIONS.md, Rotation).
    """
    om, ph, ka = np.broadcast_arrays(
        as_float_array("omega", omega), as_float_array("phi", phi), as_float_array("kappa", kappa)
    )
    so, co = np.sin(om), np.cos(om)
    sp, cp = np.sin(ph), np.cos(ph)
    sk, ck = np.sin(ka), np.cos(ka)
    R = np.empty(om.shape + (3, 3))
    R[..., 0, 0] = cp * ck
    R[..., 0, 1] = -cp * sk
    R[..., 0, 2] = sp
    R[..., 1, 0] = co * sk + so * sp * ck
    R[..., 1, 1] = co * ck - so * sp * sk
    R[..., 1, 2] = -so * cp
    R[..., 2, 0] = so * sk - co * sp * ck
    R[..., 2, 1] = so * ck + co * sp * sk
    R[..., 2, 2] = co * cp
    return R


def _check_rotation(name: str, R: ArrayLike) -> FloatArray:
    arr = as_float_array(name, R)
    if arr.shape[-2:] != (3, 3):
        raise ShapeMismatch(f"{name}: expected shape (..., 3, 3), got {arr.shape}")
    should_be_identity = arr @ np.swapaxes(arr, -1, -2)
    err = np.abs(should_be_identity - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(arr)
    if np.any(err > 1e-6) or np.any(det < 0):
        raise ShapeMismatch(f"{name}: not a proper rotation matrix (|R R^T - I| = {err.max():.3g})")
    return arr


def angles_from_matrix(R: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Omega, phi, kappa (radians) of a rotation ``R = Rx(omega) Ry(phi) Rz(kappa)``.

    ``phi = asin(m13)``, ``omega = atan2(-m23, m33)``, ``kappa = atan2(-m12, m11)``
    (CONVENTIONS.md, Rotation); phi in [-90, 90] deg, omega and kappa in (-180, 180] deg.

    Raises
    ------
    DegenerateConfiguration
        At gimbal lock (phi within about 6e-4 deg of +-90 deg), where omega and kappa are not
        separable; the message names the index of the offending matrix.
    """
    M = _check_rotation("R", R)
    cos_phi = np.hypot(M[..., 0, 0], M[..., 0, 1])
    if np.any(cos_phi < GIMBAL_LOCK_COS):
        idx = np.argwhere(np.atleast_1d(cos_phi < GIMBAL_LOCK_COS))[0]
        raise DegenerateConfiguration(
            f"R: phi is +-90 deg (gimbal lock) at index {tuple(int(i) for i in idx)}; "
            "omega and kappa are not separable"
        )
    phi = np.arctan2(M[..., 0, 2], cos_phi)
    omega = np.arctan2(-M[..., 1, 2], M[..., 2, 2])
    kappa = np.arctan2(-M[..., 0, 1], M[..., 0, 0])
    return omega, phi, kappa


def rotation_from_cam_from_world(R_cw: ArrayLike) -> FloatArray:
    """Image-to-object rotation ``R`` from COLMAP's ``cam_from_world`` rotation ``R_cw``.

    COLMAP's camera frame is x right, y down, z forward and ``R_cw`` maps object vectors into
    it, so ``R = R_cw^T diag(1, -1, -1)`` (CONVENTIONS.md, Rotation).
    """
    M = _check_rotation("R_cw", R_cw)
    return np.swapaxes(M, -1, -2) @ _FLIP


def poses_from_cam_from_world(R_cw: ArrayLike, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Projection centres ``C`` and image-to-object rotations ``R`` of COLMAP's poses.

    COLMAP's ``cam_from_world`` pose maps an object point ``X`` into the camera frame as
    ``R_cw X + t``; the projection centre is the point mapped to the origin,
    ``C = -R_cw^T t`` (COLMAP documentation, "Output format", images.txt: "the projection
    center of an image is given by -R^t * T"). ``R`` is :func:`rotation_from_cam_from_world`.

    Parameters
    ----------
    R_cw : (n, 3, 3)
    t : (n, 3)
    """
    M = _check_rotation("R_cw", R_cw)
    T = as_float_array("t", t)
    if T.shape != M.shape[:-1]:
        raise ShapeMismatch(f"t: expected shape {M.shape[:-1]}, got {T.shape}")
    C: FloatArray = -np.einsum("kji,kj->ki", M, T)
    return C, rotation_from_cam_from_world(M)


def cam_from_world_from_rotation(R: ArrayLike) -> FloatArray:
    """COLMAP's ``cam_from_world`` rotation of an image-to-object ``R``: ``diag(1,-1,-1) R^T``."""
    M = _check_rotation("R", R)
    return _FLIP @ np.swapaxes(M, -1, -2)


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrices ``[v]x`` of vectors of shape ``(..., 3)``."""
    a = as_float_array("v", v)
    out = np.zeros(a.shape[:-1] + (3, 3))
    out[..., 0, 1] = -a[..., 2]
    out[..., 0, 2] = a[..., 1]
    out[..., 1, 0] = a[..., 2]
    out[..., 1, 2] = -a[..., 0]
    out[..., 2, 0] = -a[..., 1]
    out[..., 2, 1] = a[..., 0]
    return out


def rotation_derivatives(
    omega: ArrayLike, phi: ArrayLike, kappa: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Partial derivatives ``dR/domega, dR/dphi, dR/dkappa``, each of shape ``S + (3, 3)``.

    With ``R = Rx Ry Rz`` and ``dRa/da = [e_a]x Ra`` for a rotation about axis ``e_a``:
    ``dR/domega = [e_x]x R``, ``dR/dphi = Rx [e_y]x Ry Rz``, ``dR/dkappa = R [e_z]x``.
    """
    om, ph, ka = np.broadcast_arrays(
        as_float_array("omega", omega), as_float_array("phi", phi), as_float_array("kappa", kappa)
    )
    zero = np.zeros_like(om)
    Rx = rotation_matrix(om, zero, zero)
    Ry = rotation_matrix(zero, ph, zero)
    Rz = rotation_matrix(zero, zero, ka)
    R = Rx @ Ry @ Rz
    ex, ey, ez = (skew(np.eye(3)[i]) for i in range(3))
    return ex @ R, Rx @ (ey @ Ry) @ Rz, R @ ez
