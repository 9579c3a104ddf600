"""Stage 6, absolute: the control points into the model, the model into the adjustment frame.

1. Each control and check point's rays (pixels -> ideal mm by stage 2, with the SfM poses)
   are tested for their consensus (service.photogrammetry.intersection.intersect_consensus:
   every pair, then the largest set consistent by the rays' own precision, ``sigma_px`` of the
   measurement and ``MODEL_PX`` of the SfM poses). Rays outside the consensus are dropped and
   named (PITFALLS.md: mislabelled measurements are common) unless they are within
   ``control_observation_tolerance_px`` (a floor: a ray is never dropped for less). A point
   whose rays have no consensus (two rays that disagree: no test can say which is wrong;
   several equal sets) is left out and named with its images. Two points measured at the same
   spot of one image are named.
2. The 7-parameter similarity model -> adjustment frame
   (service.photogrammetry.control.fit_similarity_robust): closed-form start, any mix of
   components, each point tested against the others with its stated sigma, its model point's
   precision and a model deformation of one GSD; no fixed distance. Missing heights of
   planimetric points (and the local frame's curvature for them) come from the model.
3. The control's geometry is judged (service.photogrammetry.control.assess_datum): weak
   directions are named in the warnings with their sigmas; a datum the control cannot fix
   refuses the job with the reason.
4. The adjustment frame is a local ENU frame at the control's centre (service.crs.LocalFrame).

With fewer than 3 usable control points, or control that cannot fix the datum (e.g. no
heights), and GNSS positions of 3 or more oriented images, the same robust similarity maps
the model's projection centres onto the GNSS positions instead.

Output keys read by adjust: ``excluded_control``, ``dropped_observations``,
``control_observations``, ``points_initial``, ``frame_centre``, ``control_given_local`` (the
given coordinates in the adjustment frame; a component not given holds the model's value, so
it is finite, and its sigma in adjust is infinite).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.crs import LocalFrame
from service.photogrammetry.control import (
    assess_datum,
    control_geometry_defect,
    fit_similarity_robust,
)
from service.photogrammetry.errors import PhotogrammetryError
from service.photogrammetry.intersection import intersect, intersect_consensus
from service.photogrammetry.rotation import rotation_from_cam_from_world

from ..errors import InputError, StageFailed
from ..pipeline import StageContext
from .interior import sfm_camera, sfm_interior_orientations

#: Uncertainty of the SfM poses seen in the image (px), added to each measurement's sigma.
MODEL_PX = 1.0
#: Two measurements of different points closer than this in one image are named (px).
SAME_SPOT_PX = 3.0


def model_poses(arrays: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Projection centres ``C = -R_cw^T t`` and image-to-model rotations of the SfM model."""
    R_cw, t = arrays["R_cw"], arrays["t"]
    C = -np.einsum("kji,kj->ki", R_cw, t)
    return C, rotation_from_cam_from_world(R_cw)


def _target_sigma(p: Any) -> list[float]:
    """Per-component sigma of a point's given coordinates, inf where not given."""
    sxy = p.sigma_xy_m if "x" in p.components else np.inf
    sz = p.sigma_z_m if "z" in p.components else np.inf
    return [sxy, sxy, sz]


def _angle(rad: float) -> str:
    deg = float(np.degrees(rad))
    return f"{deg:.2f} deg" if deg >= 1.0 else f"{1000 * deg:.0f} mdeg"


def absolute(ctx: StageContext) -> None:
    inputs = ctx.inputs
    opts = ctx.options
    meta, arr = ctx.load("sfm")
    names: list[str] = meta["images"]
    index = {n: i for i, n in enumerate(names)}
    C, R = model_poses(arr)
    refined = meta.get("refined_cameras")
    f = np.array([sfm_camera(ctx, n, refined).focal_mm for n in names])
    pp = np.array([sfm_camera(ctx, n, refined).principal_point_mm for n in names])
    ios = sfm_interior_orientations(ctx, refined)
    interior_meta = ctx.load("interior")[0]["images"]
    mm_px = {n: float(interior_meta[n]["mm_per_px"]) for n in names}
    # GSD in model units: the median depth of the tie points times pixel / focal length.
    oi, op = arr["obs_image"], arr["obs_point"]
    px_f = np.array([mm_px[n] for n in names]) / f
    gsd_model = 1.0
    if len(oi):
        depth = np.einsum("kji,kj->ki", R[oi], arr["points"][op] - C[oi])[:, 2]
        gsd_model = float(np.median(np.abs(depth) * px_f[oi]))

    # 1. The consensus of each point's rays.
    by_point: dict[str, list[Any]] = {}
    for o in inputs.observations:
        if o.image in index:
            by_point.setdefault(o.point, []).append(o)
    _same_spot(ctx, by_point)
    dropped: list[dict[str, Any]] = []
    ray_tests: dict[str, dict[str, Any]] = {}
    model_xyz: dict[str, list[float]] = {}
    model_sigma: dict[str, float] = {}
    used_obs: list[dict[str, Any]] = []
    for p in inputs.points:
        obs = by_point.get(p.name, [])
        label = f"{p.role} point '{p.name}'"
        if len({o.image for o in obs}) < 2:
            ctx.warnings.append(
                f"{label} is measured in {len(obs)} oriented image(s): "
                "outside the block or not measured; left out"
            )
            continue
        xy = np.vstack([ios[o.image].pixel_to_ideal_mm([[o.col, o.row]]) for o in obs])
        ii = np.array([index[o.image] for o in obs])
        px = np.array([mm_px[o.image] for o in obs])
        sig = np.hypot([o.sigma_px for o in obs], MODEL_PX) * px
        try:
            cons = intersect_consensus(
                image_mm=xy,
                image_index=ii,
                position=C,
                rotation=R,
                focal_mm=f,
                principal_point_mm=pp,
                sigma_mm=sig,
            )
        except PhotogrammetryError as exc:
            ctx.warnings.append(f"{label}: {exc}; left out")
            continue
        imgs = [o.image for o in obs]
        if cons.status in ("no_consensus", "ambiguous"):
            detail = (
                "its 2 rays (images "
                + ", ".join(f"'{i}'" for i in imgs)
                + ") disagree: no test can say which measurement is wrong"
                if len(obs) == 2
                else (
                    f"its {len(obs)} rays (images {', '.join(repr(i) for i in imgs)}) have no "
                    "consensus"
                    + (
                        ": equally large sets agree ("
                        + "; ".join(
                            "+".join(repr(imgs[j]) for j in cand) for cand in cons.candidates
                        )
                        + "), the data cannot tell which measurement is wrong"
                        if cons.status == "ambiguous"
                        else ": no two of them agree"
                    )
                )
            )
            ctx.warnings.append(f"{label}: {detail}; left out (check its measurements)")
            ray_tests[p.name] = {"status": cons.status, "images": imgs}
            continue
        inliers = cons.inliers.copy()
        res_px = cons.residual_mm / px
        for j in np.flatnonzero(~inliers):
            if res_px[j] <= opts.control_observation_tolerance_px:
                inliers[j] = True
        for j in np.flatnonzero(~inliers):
            dropped.append(
                {
                    "image": imgs[j],
                    "point": p.name,
                    "residual_px": float(res_px[j]),
                    "statistic": float(cons.statistic[j]),
                    "rays_agreeing": int(cons.inliers.sum()),
                }
            )
            ctx.warnings.append(
                f"measurement of '{p.name}' in image '{imgs[j]}' dropped: {res_px[j]:.1f} px "
                f"from the intersection of its {int(cons.inliers.sum())} agreeing rays "
                f"(images {', '.join(repr(imgs[k]) for k in np.flatnonzero(cons.inliers))}); "
                "a measurement of another target?"
            )
        keep = np.flatnonzero(inliers)
        point, cov = cons.point, cons.covariance
        if point is None or cov is None or not np.array_equal(inliers, cons.inliers):
            # rays within the floor taken back: the intersection of all kept rays
            try:
                res = intersect(
                    image_mm=xy[keep],
                    point_index=np.zeros(keep.size, dtype=np.int64),
                    image_index=ii[keep],
                    position=C,
                    rotation=R,
                    focal_mm=f,
                    principal_point_mm=pp,
                    weights=1.0 / sig[keep] ** 2,
                )
            except PhotogrammetryError as exc:
                ctx.warnings.append(f"{label}: {exc}; left out")
                continue
            point, cov = res.points[0], res.cofactor[0]
        ray_tests[p.name] = {
            "status": cons.status,
            "images": imgs,
            "used": [imgs[j] for j in keep],
            "residual_px": [float(v) for v in res_px],
        }
        model_xyz[p.name] = point.tolist()
        model_sigma[p.name] = float(np.sqrt(np.trace(cov) / 3.0 + gsd_model**2))
        used_obs += [
            {"image": o.image, "point": o.point, "col": o.col, "row": o.row, "sigma_px": o.sigma_px}
            for j, o in enumerate(obs)
            if inliers[j]
        ]

    # 2. The datum: control, or GNSS positions of the projection centres.
    control = [p for p in inputs.points if p.role == "control" and p.name in model_xyz]
    ts = np.array([_target_sigma(p) for p in control]).reshape(-1, 3)
    approx_given = np.array(
        [[p.X, p.Y, np.nan if p.Z is None else p.Z] for p in control], dtype=float
    ).reshape(-1, 3)
    defect = (
        control_geometry_defect(target=approx_given, target_sigma=ts)
        if len(control) >= 2
        else f"only {len(control)} control point(s) can be intersected in the oriented images"
    )
    gnss = [n for n in names if n in inputs.approximate]
    use_gnss = (len(control) < 3 or defect is not None) and len(gnss) >= 3
    if (len(control) < 3 or defect is not None) and not use_gnss:
        why = defect or f"only {len(control)} usable control point(s)"
        raise InputError(
            f"control: {why} (points {', '.join(repr(p.name) for p in control) or 'none'}), "
            f"and {len(gnss)} oriented image(s) have GNSS positions; at least 3 control "
            "points that fix the datum, or GNSS positions of 3 images, are needed",
            stage="absolute",
            code="too_few_control",
        )
    crs = inputs.project_crs()
    up = R[:, :, 2].mean(axis=0)  # image +z' (towards the sky for an aerial image)
    if use_gnss:
        if control:
            ctx.warnings.append(f"control not used for the datum: {defect}; GNSS positions used")
        apx = [inputs.approximate[n] for n in gnss]
        given = np.array([[a.X, a.Y, a.Z] for a in apx])
        src = C[[index[n] for n in gnss]]
        ts = np.array([[a.sigma_position_m] * 3 for a in apx])
        src_sigma = np.full(len(gnss), gsd_model)
        labels = [f"GNSS position of image '{n}'" for n in gnss]
        keys = list(gnss)
        centre = given.mean(axis=0)
    else:
        given = approx_given
        src = np.array([model_xyz[p.name] for p in control])
        src_sigma = np.array([model_sigma[p.name] for p in control])
        labels = [f"control point '{p.name}'" for p in control]
        keys = [p.name for p in control]
        hz = np.isfinite(given[:, 2])
        centre = np.array(
            [given[:, 0].mean(), given[:, 1].mean(), given[hz, 2].mean() if hz.any() else 0.0]
        )
    frame = LocalFrame.create(crs=crs, centre=centre)
    if frame.ballpark_vertical:
        ctx.warnings.extend(frame.notes)

    def local_of(z_fill: np.ndarray) -> np.ndarray:
        xyz = given.copy()
        xyz[:, 2] = np.where(np.isfinite(xyz[:, 2]), xyz[:, 2], z_fill)
        return frame.to_local(xyz=xyz)

    try:
        local = local_of(np.full(len(given), centre[2]))
        rob = fit_similarity_robust(
            source=src, target=local, target_sigma=ts, source_sigma=src_sigma, up=up
        )
        if not use_gnss and not np.all(np.isfinite(given[:, 2])):
            # The missing heights from the model, then once more (the frame's curvature).
            z_model = frame.from_local(enu=rob.fit.apply(src))[:, 2]
            local = local_of(z_model)
            rob = fit_similarity_robust(
                source=src, target=local, target_sigma=ts, source_sigma=src_sigma, up=up
            )
    except PhotogrammetryError as exc:
        raise StageFailed(
            f"control ({', '.join(labels)}): {exc}", stage="absolute", code="absolute_failed"
        ) from exc
    fit = rob.fit
    excluded: list[dict[str, Any]] = []
    for e in (int(x) for x in rob.excluded):
        d = rob.residual[e]
        dist = float(np.linalg.norm(np.nan_to_num(d)))
        sd = float(np.sqrt(np.nansum(rob.sigma_residual[e] ** 2)))
        excluded.append(
            {
                "point": keys[e],
                "gnss": use_gnss,
                "loo_residual_m": dist,
                "residual_m": [None if not np.isfinite(v) else float(v) for v in d],
                "sigma_m": sd,
                "statistic": float(rob.statistic[e]),
                "p_value": float(rob.p_value[e]),
            }
        )
        ctx.warnings.append(
            f"{labels[e]} excluded from the datum: its given coordinates are {dist:.2f} m "
            f"from where the others put it (expected within about {sd:.2f} m from its stated "
            f"sigma and the model's precision; test statistic {rob.statistic[e]:.1f}, "
            f"p = {rob.p_value[e]:.1e})"
        )

    # 3. The control's geometry.
    s, Rs, T = fit.scale, fit.rotation, fit.translation
    C_local = T + s * C @ Rs.T
    pts_local = T + s * arr["points"] @ Rs.T
    step = max(1, len(pts_local) // 2000)
    extent = np.vstack([C_local, pts_local[::step]])
    gsd = gsd_model * s
    kept = rob.kept
    assessment = assess_datum(
        fit=fit,
        target=np.where(np.isfinite(ts), local, np.nan)[kept],
        target_sigma=ts[kept],
        extent=extent,
        tolerance_m=max(3.0 * float(np.median(ts[kept][np.isfinite(ts[kept])])), 3.0 * gsd),
    )
    datum_report = {
        "weak": [
            {
                "kind": w.kind,
                "name": w.name,
                "sigma": w.sigma,
                "sigma_deg": float(np.degrees(w.sigma)) if w.kind == "rotation" else None,
                "effect_m": w.effect_m,
                "advice": w.advice,
            }
            for w in assessment.weak
        ],
        "rotation_sigma_deg": np.degrees(assessment.rotation_sigma_rad).tolist(),
        "scale_sigma": assessment.scale_sigma,
        "tolerance_m": assessment.tolerance_m,
        "collinearity": assessment.collinearity,
        "undetermined": assessment.undetermined,
    }
    what = "GNSS positions" if use_gnss else "control"
    if assessment.undetermined:
        raise InputError(
            f"{what} ({', '.join(k for k, u in zip(keys, kept, strict=True) if u)}): "
            f"{assessment.reason}",
            stage="absolute",
            code="weak_control",
        )
    for w in assessment.weak:
        size = _angle(w.sigma) if w.kind == "rotation" else f"{1e6 * w.sigma:.0f} ppm"
        ctx.warnings.append(
            f"weak datum from the {what}: {w.name} has a standard deviation of {size} "
            f"(moves the block's edge by {w.effect_m:.2f} m); control that would fix it: "
            f"{w.advice}"
        )
    R_local = np.einsum("ij,kjl->kil", Rs, R)
    ctrl_model = {n: (T + s * Rs @ np.asarray(x)).tolist() for n, x in model_xyz.items()}
    given_local: dict[str, list[float]] = {}
    if not use_gnss:
        for p, row in zip(control, local, strict=True):
            given_local[p.name] = row.tolist()
    # Check points (and control left out above) in the adjustment frame; a missing
    # component from the model point.
    others = [p for p in inputs.points if p.name in model_xyz and p.name not in given_local]
    if others:
        xyz = np.array([[p.X, p.Y, np.nan if p.Z is None else p.Z] for p in others], dtype=float)
        model_crs = frame.from_local(enu=np.array([ctrl_model[p.name] for p in others]))
        xyz = np.where(np.isfinite(xyz), xyz, model_crs)
        for p, row in zip(others, frame.to_local(xyz=xyz), strict=True):
            given_local[p.name] = row.tolist()
    ctx.save(
        {
            "frame_centre": centre.tolist(),
            "scale": s,
            "similarity_residuals_m": {
                key: fit.residuals[i].tolist() for i, key in enumerate(keys) if kept[i]
            },
            "similarity_tests": {
                key: {
                    "statistic": None if not np.isfinite(rob.statistic[i]) else rob.statistic[i],
                    "dof": int(rob.dof[i]),
                    "kept": bool(kept[i]),
                }
                for i, key in enumerate(keys)
            },
            "datum": "gnss" if use_gnss else "control",
            "datum_assessment": datum_report,
            "excluded_control": excluded,
            "dropped_observations": dropped,
            "control_observations": used_obs,
            "ray_tests": ray_tests,
            "points_initial": ctrl_model,
            "control_given_local": given_local,
        },
        {"C": C_local, "R": R_local, "points": pts_local},
    )


def _same_spot(ctx: StageContext, by_point: dict[str, list[Any]]) -> None:
    """Name two points measured at the same spot of one image (one of them mislabelled)."""
    per_image: dict[str, list[Any]] = {}
    for obs in by_point.values():
        for o in obs:
            per_image.setdefault(o.image, []).append(o)
    for image, obs in per_image.items():
        for a in range(len(obs)):
            for b in range(a + 1, len(obs)):
                d = float(np.hypot(obs[a].col - obs[b].col, obs[a].row - obs[b].row))
                if d <= SAME_SPOT_PX:
                    ctx.warnings.append(
                        f"points '{obs[a].point}' and '{obs[b].point}' are measured at the "
                        f"same spot of image '{image}' ({d:.1f} px apart): one of them is "
                        "probably mislabelled"
                    )
