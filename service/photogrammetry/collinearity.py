"""The collinearity equations: object -> image, image + known height -> object, Jacobians.

With ``R`` the image-to-object rotation of :mod:`.rotation` (CONVENTIONS.md, Rotation)::

    x' = x0 - f (r11 dX + r21 dY + r31 dZ) / (r13 dX + r23 dY + r33 dZ)
    y' = y0 - f (r12 dX + r22 dY + r32 dZ) / (r13 dX + r23 dY + r33 dZ)
    dX = X - X0,  dY = Y - Y0,  dZ = Z - Z0

that is ``q = R^T (X - X0)``, ``x' = x0 - f q1 / q3``, ``y' = y0 - f q2 / q3``. The seed
(section "Rovnice kolinearity") writes the same with ``m_ij`` the elements of ``R^T``. The
inverse for a known ``Z`` is the seed's form, right as written with ``R``::

    X = X0 + (Z - Z0) (r11 x + r12 y - r13 f) / (r31 x + r32 y - r33 f)
    Y = Y0 + (Z - Z0) (r21 x + r22 y - r23 f) / (r31 x + r32 y - r33 f)

All functions broadcast: one image and many points (``position (3,)``, ``rotation (3, 3)``,
points ``(n, 3)``), or one row per observation (``(n, 3)``, ``(n, 3, 3)``, ``(n, 3)``).
Units: image coordinates and the camera constant in mm, object coordinates in m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validate import FloatArray, as_float_array, readonly
from .errors import DegenerateConfiguration, ShapeMismatch
from .rotation import rotation_derivatives, rotation_matrix

__all__ = [
    "ProjectionJacobians",
    "image_rays",
    "image_to_object",
    "project",
    "project_with_jacobians",
]


def _vec(name: str, value: ArrayLike, dim: int) -> FloatArray:
    arr = as_float_array(name, value)
    if arr.ndim == 0 or arr.shape[-1] != dim:
        raise ShapeMismatch(f"{name}: expected shape (..., {dim}), got {arr.shape}")
    return arr


def _rot(name: str, value: ArrayLike) -> FloatArray:
    arr = as_float_array(name, value)
    if arr.shape[-2:] != (3, 3):
        raise ShapeMismatch(f"{name}: expected shape (..., 3, 3), got {arr.shape}")
    return arr


def _focal(value: ArrayLike) -> FloatArray:
    f = as_float_array("focal_mm", value)
    if np.any(f <= 0):
        raise ShapeMismatch(f"focal_mm: must be > 0, got {f.min()}")
    return f


def _first_bad(mask: NDArray[np.bool_]) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(np.atleast_1d(mask))[0])


def project(
    *,
    object_xyz: ArrayLike,
    position: ArrayLike,
    rotation: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
    allow_behind: bool = False,
) -> FloatArray:
    """Image coordinates (mm) of object points by the collinearity equations.

    Parameters
    ----------
    object_xyz : (..., 3)
        Object points X, Y, Z (m).
    position : (..., 3)
        Projection centres X0, Y0, Z0 (m).
    rotation : (..., 3, 3)
        Image-to-object rotations ``R`` (CONVENTIONS.md).
    focal_mm : scalar or (...)
        Camera constant f (mm).
    principal_point_mm : (..., 2)
        Principal point x0, y0 (mm) in the image frame.
    allow_behind : bool
        Points behind the camera (``q3 >= 0``) raise unless this is true.

    Returns
    -------
    (..., 2) image coordinates x', y' (mm).

    Notes
    -----
    Collinearity equations of the seed, section "Rovnice kolinearity", with ``R^T``
    (CONVENTIONS.md, Rotation).
    """
    X = _vec("object_xyz", object_xyz, 3)
    X0 = _vec("position", position, 3)
    R = _rot("rotation", rotation)
    f = _focal(focal_mm)
    pp = _vec("principal_point_mm", principal_point_mm, 2)
    q = np.einsum("...ji,...j->...i", R, X - X0)
    w = q[..., 2]
    bad = w >= 0 if not allow_behind else w == 0
    if np.any(bad):
        raise DegenerateConfiguration(
            f"object_xyz: point at index {_first_bad(bad)} is "
            + ("in the plane of the projection centre" if allow_behind else "behind the camera")
        )
    out = np.empty(np.broadcast_shapes(q.shape[:-1] + (2,), pp.shape))
    out[..., 0] = pp[..., 0] - f * q[..., 0] / w
    out[..., 1] = pp[..., 1] - f * q[..., 1] / w
    return out


@dataclass(frozen=True)
class ProjectionJacobians:
    """Projected image coordinates and their partial derivatives.

    Attributes
    ----------
    image_mm : (..., 2)
        x', y' (mm).
    d_exterior : (..., 2, 6)
        Derivatives by X0, Y0, Z0 (mm/m), omega, phi, kappa (mm/rad).
    d_point : (..., 2, 3)
        Derivatives by X, Y, Z of the object point (mm/m).
    d_interior : (..., 2, 3)
        Derivatives by f, x0, y0 (mm/mm).
    """

    image_mm: FloatArray
    d_exterior: FloatArray
    d_point: FloatArray
    d_interior: FloatArray


def project_with_jacobians(
    *,
    object_xyz: ArrayLike,
    position: ArrayLike,
    angles: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
) -> ProjectionJacobians:
    """Collinearity projection and its analytic Jacobians.

    Parameters
    ----------
    object_xyz : (..., 3)
    position : (..., 3)
    angles : (..., 3)
        omega, phi, kappa (radians) of ``R = Rx(omega) Ry(phi) Rz(kappa)``.
    focal_mm : scalar or (...)
    principal_point_mm : (..., 2)

    Notes
    -----
    With ``q = R^T (X - X0)``, ``x = x0 - f q1/q3``, ``y = y0 - f q2/q3`` (seed, "Rovnice
    kolinearity"; CONVENTIONS.md)::

        dx/dq = -f (1/q3, 0, -q1/q3^2),   dy/dq = -f (0, 1/q3, -q2/q3^2)
        dq/dX = R^T,  dq/dX0 = -R^T,  dq/da = (dR/da)^T (X - X0)

    with ``dR/da`` from :func:`.rotation.rotation_derivatives`. Derivatives by f are
    ``-q1/q3`` and ``-q2/q3``; by x0, y0 the identity.
    """
    X = _vec("object_xyz", object_xyz, 3)
    X0 = _vec("position", position, 3)
    ang = _vec("angles", angles, 3)
    f = _focal(focal_mm)
    pp = _vec("principal_point_mm", principal_point_mm, 2)
    R = rotation_matrix(ang[..., 0], ang[..., 1], ang[..., 2])
    dRo, dRp, dRk = rotation_derivatives(ang[..., 0], ang[..., 1], ang[..., 2])
    d = X - X0
    q = np.einsum("...ji,...j->...i", R, d)
    w = q[..., 2]
    if np.any(w == 0):
        raise DegenerateConfiguration(
            f"object_xyz: point at index {_first_bad(w == 0)} is in the plane of the centre"
        )
    shape = np.broadcast_shapes(q.shape[:-1], np.shape(f), pp.shape[:-1])
    fb = np.broadcast_to(f, shape)
    inv_w = 1.0 / w
    # dxy/dq, shape (..., 2, 3)
    dxy_dq = np.zeros(shape + (2, 3))
    dxy_dq[..., 0, 0] = -fb * inv_w
    dxy_dq[..., 0, 2] = fb * q[..., 0] * inv_w**2
    dxy_dq[..., 1, 1] = -fb * inv_w
    dxy_dq[..., 1, 2] = fb * q[..., 1] * inv_w**2
    RT = np.swapaxes(R, -1, -2)
    d_point = dxy_dq @ RT
    dq_dang = np.stack(
        [np.einsum("...ji,...j->...i", dR, d) for dR in (dRo, dRp, dRk)], axis=-1
    )  # (..., 3, 3): column k is dq/dangle_k
    d_ext = np.concatenate([-d_point, dxy_dq @ dq_dang], axis=-1)
    image = np.empty(shape + (2,))
    image[..., 0] = pp[..., 0] - fb * q[..., 0] * inv_w
    image[..., 1] = pp[..., 1] - fb * q[..., 1] * inv_w
    d_int = np.zeros(shape + (2, 3))
    d_int[..., 0, 0] = -q[..., 0] * inv_w
    d_int[..., 1, 0] = -q[..., 1] * inv_w
    d_int[..., 0, 1] = 1.0
    d_int[..., 1, 2] = 1.0
    return ProjectionJacobians(
        image_mm=readonly(image),
        d_exterior=readonly(d_ext),
        d_point=readonly(np.broadcast_to(d_point, shape + (2, 3))),
        d_interior=readonly(d_int),
    )


def image_rays(
    *,
    image_mm: ArrayLike,
    rotation: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
) -> FloatArray:
    """Unit object-space directions ``R (x - x0, y - y0, -f) / |...|`` of image points.

    Returns an array of shape ``(..., 3)``; the ray from the projection centre through the
    image point runs along ``+direction`` (CONVENTIONS.md, Rotation).
    """
    xy = _vec("image_mm", image_mm, 2)
    R = _rot("rotation", rotation)
    f = _focal(focal_mm)
    pp = _vec("principal_point_mm", principal_point_mm, 2)
    rel = xy - pp
    shape = np.broadcast_shapes(rel.shape[:-1], np.shape(f))
    p = np.empty(shape + (3,))
    p[..., 0] = rel[..., 0]
    p[..., 1] = rel[..., 1]
    p[..., 2] = -np.broadcast_to(f, shape)
    d = np.einsum("...ij,...j->...i", R, p)
    out: FloatArray = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return out


def image_to_object(
    *,
    image_mm: ArrayLike,
    Z: ArrayLike,
    position: ArrayLike,
    rotation: ArrayLike,
    focal_mm: ArrayLike,
    principal_point_mm: ArrayLike = (0.0, 0.0),
) -> FloatArray:
    """Object coordinates of image points on the horizontal plane(s) of height ``Z``.

    The seed's inverse collinearity equations (section "Rovnice kolinearity")::

        X = X0 + (Z - Z0) (r11 x + r12 y - r13 f) / (r31 x + r32 y - r33 f)
        Y = Y0 + (Z - Z0) (r21 x + r22 y - r23 f) / (r31 x + r32 y - r33 f)

    with ``x = x' - x0``, ``y = y' - y0``. Returns ``(..., 3)`` (X, Y, Z).

    Raises
    ------
    DegenerateConfiguration
        If a ray is parallel to the plane or meets it behind the camera.
    """
    xy = _vec("image_mm", image_mm, 2)
    Zp = as_float_array("Z", Z)
    X0 = _vec("position", position, 3)
    R = _rot("rotation", rotation)
    f = _focal(focal_mm)
    pp = _vec("principal_point_mm", principal_point_mm, 2)
    x = xy[..., 0] - pp[..., 0]
    y = xy[..., 1] - pp[..., 1]
    num_x = R[..., 0, 0] * x + R[..., 0, 1] * y - R[..., 0, 2] * f
    num_y = R[..., 1, 0] * x + R[..., 1, 1] * y - R[..., 1, 2] * f
    den = R[..., 2, 0] * x + R[..., 2, 1] * y - R[..., 2, 2] * f
    dz = Zp - X0[..., 2]
    scale_den = np.abs(den) <= 1e-12 * np.maximum(np.abs(num_x) + np.abs(num_y), 1.0)
    if np.any(scale_den):
        raise DegenerateConfiguration(
            f"image_mm: ray at index {_first_bad(scale_den)} is parallel to the plane Z"
        )
    lam = dz / den
    if np.any(lam < 0):
        raise DegenerateConfiguration(
            f"image_mm: ray at index {_first_bad(lam < 0)} meets the plane Z behind the camera"
        )
    shape = np.broadcast_shapes(lam.shape, X0.shape[:-1])
    out = np.empty(shape + (3,))
    out[..., 0] = X0[..., 0] + lam * num_x
    out[..., 1] = X0[..., 1] + lam * num_y
    out[..., 2] = np.broadcast_to(Zp, shape)
    return out
