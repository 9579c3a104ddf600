"""Stage 7, adjust: the bundle block adjustment with control and check points, and the
results back in the project CRS with omega-phi-kappa relative to grid east/north/up.

Tie points (from the SfM, in ideal mm) and the control/check measurements (tested and
converted to ideal mm in stage 6, ``image_mm`` and ``sigma_mm`` of its
``control_observations``) enter with their sigmas (``image_sigma_um``; the user's ``sigma_px``
for measured points).

Variance components (service.photogrammetry.bundle.variance, Förstner 1979; Koch 1999,
sec. 3.7): the sigmas of the tie measurements (half a pixel to start), the control
measurements (the user's ``sigma_px``), the control coordinates, GNSS positions and IMU
attitudes are estimated from the block and applied, unless the job fixes a group
(``fixed_sigma_groups``; ``image_sigma_um`` given fixes the tie measurements) or the group has
too little redundancy (said so). A fixed half pixel made sigma0 about 0.3 and every reported
sigma 2-6 times too small; control measurements stated at 0.5 px while good to 0.2 px made
them 1.7-2.9 times too large. Each control point is tested as a whole against its
intersection from the block without it before data snooping; a failing one is named and
becomes a tie point (its measurements stay).

Control points excluded by stage 6 stay in the block as tie points. Output orientation:
``R_out = M R_local`` with ``M`` the station rotation of service.crs.LocalFrame (CONVENTIONS.md,
the last Rotation bullet); the angles' covariance is propagated through that map numerically
(central differences).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.crs import LocalFrame
from service.photogrammetry.bundle.problem import PointRole, problem_from_arrays
from service.photogrammetry.bundle.self_calibration import (
    calibration_setup,
    calibration_table,
)
from service.photogrammetry.bundle.solver import AdjustmentOptions
from service.photogrammetry.bundle.variance import adjust_with_variance_components
from service.photogrammetry.rotation import (
    angles_from_matrix,
    from_radians,
    to_radians,
)
from service.photogrammetry.tracks import MIN_IMAGES, images_per_point

from ..context import StageContext
from ..outputs import AbsoluteOutput, AdjustOutput, InteriorOutput, SfmOutput


def adjust(ctx: StageContext) -> None:
    inputs = ctx.inputs
    opts = ctx.options.adjustment
    sfm = ctx.output(SfmOutput)
    ab = ctx.output(AbsoluteOutput)
    # The images and tie points of the block and of the separate models that absolute joined
    # through control (its output; the SfM's main model in an older one).
    names = ab.images if ab.images is not None else sfm.images
    if ab.obs_image is not None and ab.obs_point is not None and ab.obs_mm is not None:
        tie_image, tie_point, tie_mm = ab.obs_image, ab.obs_point, ab.obs_mm
    else:
        tie_image, tie_point, tie_mm = sfm.model.obs_image, sfm.model.obs_point, sfm.model.obs_mm
    index = {n: i for i, n in enumerate(names)}
    interior = ctx.output(InteriorOutput)
    mm_px = np.array([interior.mm_per_px(n) for n in names])
    n_tie = ab.points.shape[0]

    excluded = {e["point"] for e in ab.excluded_control if not e.get("gnss")}
    bad_gnss = {e["point"] for e in ab.excluded_control if e.get("gnss")}
    measured = [p for p in inputs.points if p.name in ab.points_initial]
    point_names = [f"tie {j}" for j in range(n_tie)] + [p.name for p in measured]
    role = np.zeros(len(point_names), dtype=np.int64)
    given = np.zeros((len(point_names), 3))
    sigma = np.full((len(point_names), 3), np.inf)
    crs = inputs.project_crs()
    frame = LocalFrame.create(crs=crs, centre=ab.frame_centre)
    # The given coordinates in the adjustment frame from absolute (a component not given holds
    # the model's value there, finite, and keeps sigma inf below).
    given_local = ab.control_given_local
    if measured and not all(p.name in given_local for p in measured):
        local = frame.to_local(xyz=np.array([[p.X, p.Y, p.Z] for p in measured]))
    for a, p in enumerate(measured):
        j = n_tie + a
        given[j] = given_local[p.name] if p.name in given_local else local[a]
        if p.role == "check":
            role[j] = PointRole.CHECK
        elif p.name in excluded:
            role[j] = PointRole.TIE
        else:
            role[j] = PointRole.CONTROL
            if "x" in p.components:
                sigma[j, :2] = p.sigma_xy_m
            if "z" in p.components:
                sigma[j, 2] = p.sigma_z_m
    initial = np.vstack(
        [
            ab.points,
            np.array([ab.points_initial[p.name] for p in measured]).reshape(-1, 3),
        ]
    )
    # Observations: tie points, then the tested control/check measurements.
    tie_sigma = opts.image_sigma_um / 1000.0 if opts.image_sigma_um else 0.5 * mm_px
    obs_i = [tie_image]
    obs_p = [tie_point]
    obs_mm = [tie_mm]
    obs_s = [np.broadcast_to(tie_sigma, (len(names),))[tie_image]]
    pidx = {p.name: n_tie + a for a, p in enumerate(measured)}
    # The control measurements in ideal mm with their own sigma, as absolute converted them
    # (through the SfM's cameras) and tested them.
    for o in ab.control_observations:
        obs_i.append(np.array([index[o["image"]]]))
        obs_p.append(np.array([pidx[o["point"]]]))
        obs_mm.append(np.array([o["image_mm"]], dtype=float))
        obs_s.append(np.array([o["sigma_mm"]], dtype=float))
    oi = np.concatenate(obs_i).astype(np.int64)
    # GNSS positions (and IMU angles) of the images, in the adjustment frame.
    unit = inputs.angle_unit
    g_img = [i for i, n in enumerate(names) if n in inputs.approximate and n not in bad_gnss]
    approx = [inputs.approximate[names[i]] for i in g_img]
    g_xyz = frame.to_local(xyz=[[g.X, g.Y, g.Z] for g in approx]) if approx else np.zeros((0, 3))
    g_sig = np.array([[g.sigma_position_m] * 3 for g in approx]).reshape(-1, 3)
    imu = [(i, g) for i, g in zip(g_img, approx, strict=True) if g.angles and g.sigma_angle]
    imu_ang = np.zeros((len(imu), 3))
    imu_sig = np.zeros((len(imu), 3))
    for q, (_, g) in enumerate(imu):
        assert g.angles is not None
        assert g.sigma_angle is not None
        # Given relative to the station's grid axes: R_local = M^T R_out (CONVENTIONS.md).
        imu_ang[q] = frame.attitudes_from_crs(
            xyz=[[g.X, g.Y, g.Z]],
            angles=[to_radians(g.angles, unit)],  # type: ignore[arg-type]
        )[0]
        imu_sig[q] = float(to_radians(g.sigma_angle, unit))  # type: ignore[arg-type]
    obs_sigma = np.concatenate(obs_s)
    # One camera of the adjustment (and one self-calibration group) per camera of the block
    # that an oriented image uses, in name order.
    cam_names = sorted({inputs.image_camera[n] for n in names})
    image_camera = np.array([cam_names.index(inputs.image_camera[n]) for n in names])
    cal = calibration_setup(
        inputs.cameras, cam_names, sfm.refined_cameras, tuple(opts.self_calibration)
    )
    is_tie = np.concatenate(obs_p) < n_tie

    def build(position: Any, angles: Any, points: Any, obs_sig: np.ndarray) -> Any:
        return problem_from_arrays(
            image_camera=image_camera,
            position=position,
            angles=angles,
            focal_mm=cal.focal_mm,
            principal_point_mm=cal.principal_point_mm,
            calibration_prior=cal.prior,
            calibration_prior_sigma=cal.prior_sigma,
            camera_names=cam_names,
            points=points,
            point_role=role,
            obs_image=oi,
            obs_point=np.concatenate(obs_p).astype(np.int64),
            obs_mm=np.vstack(obs_mm),
            obs_sigma_mm=obs_sig,
            obs_mm_per_px=mm_px[oi],
            control_xyz=given,
            control_sigma_m=sigma,
            gnss_image=np.asarray(g_img, dtype=np.int64),
            gnss_xyz=g_xyz,
            gnss_sigma_m=g_sig,
            imu_image=np.asarray([i for i, _ in imu], dtype=np.int64),
            imu_angles=imu_ang,
            imu_sigma_rad=imu_sig,
            image_names=names,
            point_names=point_names,
        )

    settings = AdjustmentOptions(
        robust=opts.robust,
        blunder_detection=opts.blunder_detection,
        self_calibration=cal.groups,
        max_iterations=opts.max_iterations,
    )
    angles0 = np.stack(angles_from_matrix(ab.R), axis=-1)
    fixed = set(opts.fixed_sigma_groups) | ({"tie_measurements"} if opts.image_sigma_um else set())
    block = adjust_with_variance_components(
        build(ab.C, angles0, initial, obs_sigma),
        settings,
        control_measurement=~is_tie,
        fixed_groups=fixed,
    )
    result, problem = block.result, block.problem
    tie_factor = block.variance.factors["tie_measurements"]
    tie_sigma = tie_sigma * tie_factor
    components = block.summary()
    for row in components:  # the IMU group in the project's angle unit
        if row["unit"] == "rad":
            for key in ("apriori_sigma", "sigma"):
                if row[key] is not None:
                    row[key] = float(from_radians(row[key], unit))  # type: ignore[arg-type]
            row["unit"] = unit
    factors = {c["group"]: c["posterior_factor"] for c in components}
    ctx.warnings.extend(block.warnings)
    # Back to the project CRS.
    C_out = frame.from_local(enu=result.position)
    ang_out = frame.attitudes_to_crs(xyz=C_out, angles=result.angles)
    cov = result.covariance_exterior
    sig_out = np.zeros((len(names), 6))
    if cov is not None:
        cov_out = frame.exterior_covariance_to_crs(xyz=C_out, angles=result.angles, covariance=cov)
        sig_out = np.sqrt(np.clip(np.diagonal(cov_out, axis1=1, axis2=2), 0.0, None))
    # Angles stay in radians in the stage's output; the results (the files, the service's
    # rows) have them in the project's unit (AdjustOutput.exterior_in).
    exterior = [
        {
            "image": n,
            "X": float(C_out[i, 0]),
            "Y": float(C_out[i, 1]),
            "Z": float(C_out[i, 2]),
            "omega": float(ang_out[i, 0]),
            "phi": float(ang_out[i, 1]),
            "kappa": float(ang_out[i, 2]),
            "sigma": {
                "X": float(sig_out[i, 0]),
                "Y": float(sig_out[i, 1]),
                "Z": float(sig_out[i, 2]),
                "omega": float(sig_out[i, 3]),
                "phi": float(sig_out[i, 4]),
                "kappa": float(sig_out[i, 5]),
            },
        }
        for i, n in enumerate(names)
    ]
    pts_out = frame.from_local(enu=result.points[n_tie:]) if measured else np.zeros((0, 3))
    points: list[dict[str, Any]] = []
    rejected_control = {r.point for r in result.rejections if r.kind == "control"}
    for a, p in enumerate(measured):
        j = n_tie + a
        ok = role[j] != PointRole.CHECK or bool(result.check_intersected[j])
        adj = pts_out[a]
        points.append(
            {
                "name": p.name,
                "role": p.role,
                "used_as_control": bool(
                    problem.point_role[j] == PointRole.CONTROL and p.name not in rejected_control
                ),
                "given": {"X": p.X, "Y": p.Y, "Z": p.Z},
                "adjusted": {"X": float(adj[0]), "Y": float(adj[1]), "Z": float(adj[2])}
                if ok
                else None,
                # A component that was not given has no residual (null).
                "residual": (
                    {
                        "dX": float(adj[0] - p.X) if "x" in p.components else None,
                        "dY": float(adj[1] - p.Y) if "x" in p.components else None,
                        "dZ": float(adj[2] - p.Z)
                        if "z" in p.components and p.Z is not None
                        else None,
                    }
                    if ok
                    else None
                ),
                "images": int(np.sum(problem.obs_point == j)),
            }
        )
        left_out = block.partial_control.get(p.name, "")
        point_row: dict[str, Any] = points[-1]
        if left_out and point_row["residual"] is not None:
            # A component that failed the control point test is not control: no residual.
            for comp in left_out:
                point_row["residual"][f"d{comp}"] = None
            point_row["components_left_out"] = left_out
    rejections = [
        {
            "kind": r.kind,
            "image": r.image,
            "point": r.point,
            "normalized_residual": r.normalized_residual,
            "residual": list(r.residual),
        }
        for r in result.rejections
    ]
    used = result.used
    tie_used = used & (problem.obs_point < n_tie)
    n_img = images_per_point(problem.obs_point[tie_used], problem.obs_image[tie_used], n_tie)
    mult = np.bincount(n_img)
    ctx.save_output(
        AdjustOutput(
            exterior=exterior,
            points=points,
            sigma0=result.sigma0,
            redundancy=result.redundancy,
            observations=result.n_equations,
            unknowns=result.n_unknowns,
            iterations=result.iterations,
            datum=result.datum,
            rms_image_residual_um=1000 * float(np.sqrt(np.mean(result.residuals_mm[used] ** 2))),
            rms_image_residual_px=float(np.sqrt(np.mean(result.residuals_px[used] ** 2))),
            tie_points=int(np.sum(n_img >= MIN_IMAGES)),
            multiplicity_histogram={
                str(k): int(v) for k, v in enumerate(mult) if k >= MIN_IMAGES and v
            },
            rejected_observations=rejections,
            image_sigma_um=float(np.median(np.atleast_1d(tie_sigma)) * 1000),
            image_sigma_estimated=any(
                c["applied"] for c in components if c["group"] == "tie_measurements"
            ),
            tie_sigma_factor=tie_factor,
            exterior_angle_unit="rad",
            adjustment_runs=block.runs,
            variance_factors=factors,
            variance_components=components,
            control_point_tests=[
                {**t.as_dict(), "components_left_out": block.partial_control.get(t.name)}
                for t in block.control_tests
            ],
            control_turned_into_tie_points=list(block.demoted),
            control_components_left_out=dict(block.partial_control),
            adjustment_timings=result.timings,
            calibration=None if result.calibration is None else result.calibration.tolist(),
            calibration_cameras=cam_names,
            calibration_table=calibration_table(result, cal, cam_names),
            tie_point_xyz=frame.from_local(enu=result.points[:n_tie])
            if n_tie
            else np.zeros((0, 3)),
            # The tracks that the adjustment kept: tie point index and image index (into
            # ``exterior``) of every used tie observation.
            tie_obs_point=problem.obs_point[tie_used].astype(np.int64),
            tie_obs_image=problem.obs_image[tie_used].astype(np.int64),
        )
    )
