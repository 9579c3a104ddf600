"""Seeded synthetic bundle problems shared by the bundle tests (service.photogrammetry.
simulate): a problem with fields changed or observations dropped, and a consumer camera's
flat block with strong radial distortion."""

from __future__ import annotations

import dataclasses

import numpy as np

from service.photogrammetry.bundle.problem import BundleProblem, problem_from_arrays
from service.synthetic.simulate import SyntheticBlock, simulate_block

#: All self-calibration groups.
ALL = ("focal", "principal_point", "radial", "decentring")
PIXEL = 0.006  # mm: 4000 x 3000 px on 24 x 18 mm, a 12 MP frame
CORNER = 15.0  # mm, the half diagonal


def with_changes(p, **changes):  # type: ignore[no-untyped-def]
    """The problem ``p`` (its observations, control, GNSS and IMU) with ``changes``."""
    fields = dict(
        image_camera=p.image_camera,
        position=p.position,
        angles=p.angles,
        focal_mm=p.focal_mm,
        principal_point_mm=p.principal_point_mm,
        points=p.points,
        point_role=p.point_role,
        obs_image=p.obs_image,
        obs_point=p.obs_point,
        obs_mm=p.obs_mm,
        obs_sigma_mm=p.obs_sigma_mm,
        control_xyz=p.control_xyz,
        control_sigma_m=p.control_sigma_m,
        gnss_image=p.gnss_image,
        gnss_xyz=p.gnss_xyz,
        gnss_sigma_m=p.gnss_sigma_m,
        imu_image=p.imu_image,
        imu_angles=p.imu_angles,
        imu_sigma_rad=p.imu_sigma_rad,
        image_names=p.image_names,
        point_names=p.point_names,
    )
    fields.update(changes)
    return problem_from_arrays(**fields)


def subset(p, keep):  # type: ignore[no-untyped-def]
    """The problem ``p`` with only the observations ``keep``."""
    keep = np.sort(keep)
    return with_changes(
        p,
        obs_image=p.obs_image[keep],
        obs_point=p.obs_point[keep],
        obs_mm=p.obs_mm[keep],
        obs_sigma_mm=p.obs_sigma_mm[keep],
    )


def consumer_block(seed: int, *, relief: float = 5.0) -> tuple[SyntheticBlock, float]:
    """A 3 x 8 block of a 12 MP, 30 mm consumer camera at 300 m over flat ground, 10 control
    points, 0.25 px noise, start points intersected; the image coordinates carry a barrel
    distortion of 60 px at the frame corner (k1 = -0.36 mm / 15^3 mm^3)."""
    b = simulate_block(
        rng_seed=seed,
        strips=3,
        images_per_strip=8,
        focal_mm=30.0,
        format_mm=(18.0, 24.0),
        pixel_mm=PIXEL,
        flying_height_m=300.0,
        terrain_relief_m=relief,
        tilt_sigma_deg=1.0,
        image_sigma_mm=0.0015,
        control=10,
        tie_points_per_image=200,
        initial_points="intersect",
        initial_position_sigma_m=5.0,
        initial_angle_sigma_deg=2.0,
    )
    k1 = -60 * PIXEL / CORNER**3
    return b, k1


def distorted(b: SyntheticBlock, k1: float, **changes: object) -> BundleProblem:
    p = b.problem
    u = np.asarray(p.obs_mm)
    fields = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
    fields.update(obs_mm=u * (1 + k1 * (u**2).sum(axis=1))[:, None], **changes)
    fields.pop("calibration_prior")
    fields.pop("calibration_start")
    return problem_from_arrays(**fields)
