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

5. Separate models of the SfM (``parts`` of the sfm stage: images that share no usable tie
   points with the block, each model in its own arbitrary frame) are each put into the
   adjustment frame by their own control (:func:`_place_part`): the control points measured in
   at least 2 of its images are intersected in its frame as in step 1, the same robust
   similarity maps them onto their given coordinates and the datum is judged as in step 3; at
   least 3 control points that fix the datum are needed. A placed part is named ("joined to the
   block through control points ...") and adjusted with the block (its tie points separate
   points, the control tying it to the frame); a part its control cannot place is named with
   the reason and left out.

Output keys read by adjust: ``images`` (the block's and the joined parts' images, in the order
of the arrays), ``excluded_control``, ``dropped_observations``, ``control_observations``,
``points_initial``, ``frame_centre``, ``control_given_local`` (the given coordinates in the
adjustment frame; a component not given holds the model's value, so it is finite, and its
sigma in adjust is infinite); arrays ``C``, ``R``, ``points`` (tie points) and the tie
observations ``obs_image``, ``obs_point``, ``obs_mm`` (the sfm stage's, the parts' appended
with their image and point indices shifted).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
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

from ..context import StageContext
from ..errors import InputError, StageFailed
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


def _weak_messages(assessment: Any, lead: str, whose: str) -> list[str]:
    """One warning per weak datum direction of a control assessment (its sigma, the shift
    it allows at the edge, the control that would fix it)."""
    out = []
    for w in assessment.weak:
        size = _angle(w.sigma) if w.kind == "rotation" else f"{1e6 * w.sigma:.0f} ppm"
        out.append(
            f"{lead}: {w.name} has a standard deviation of {size} (moves {whose} edge by "
            f"{w.effect_m:.2f} m); control that would fix it: {w.advice}"
        )
    return out


def absolute(ctx: StageContext) -> None:
    inputs = ctx.inputs
    meta, arr = ctx.load("sfm")
    names: list[str] = meta["images"]
    index = {n: i for i, n in enumerate(names)}
    C, R = model_poses(arr)
    refined = meta.get("refined_cameras")
    f = np.array([sfm_camera(ctx, n, refined).focal_mm for n in names])
    pp = np.array([sfm_camera(ctx, n, refined).principal_point_mm for n in names])
    ios = sfm_interior_orientations(ctx, refined)
    interior_meta = ctx.load("interior")[0]["images"]
    mm_px = {n: float(interior_meta[n]["mm_per_px"]) for n in interior_meta}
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
    in_parts = {n for part in meta.get("parts", []) for n in part["images"]}
    rays = _intersect_points(
        ctx,
        by_point,
        index,
        (C, R, f, pp),
        ios,
        mm_px,
        gsd_model,
        missing=lambda name: (
            not any(o.image in in_parts for o in inputs.observations if o.point == name)
        ),
    )
    dropped, ray_tests, model_xyz, model_sigma, used_obs = (
        rays.dropped,
        rays.ray_tests,
        rays.model_xyz,
        rays.model_sigma,
        rays.used_obs,
    )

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
    ctx.warnings.extend(_weak_messages(assessment, f"weak datum from the {what}", "the block's"))
    R_local = np.einsum("ij,kjl->kil", Rs, R)
    ctrl_model = {n: (T + s * Rs @ np.asarray(x)).tolist() for n, x in model_xyz.items()}
    given_local: dict[str, list[float]] = {}
    if not use_gnss:
        for p, row in zip(control, local, strict=True):
            given_local[p.name] = row.tolist()
    # 5. The separate models of the SfM, each placed by its own control.
    all_names = list(names)
    C_all, R_all, pts_all = [C_local], [R_local], [pts_local]
    obs_image, obs_point, obs_mm = [arr["obs_image"]], [arr["obs_point"]], [arr["obs_mm"]]
    for k, part in enumerate(meta.get("parts", []), start=1):
        placed = _place_part(
            ctx,
            part["images"],
            {key[len(f"part{k}_") :]: v for key, v in arr.items() if key.startswith(f"part{k}_")},
            frame,
            ios,
            mm_px,
            refined,
        )
        if placed is None:
            continue
        obs_image.append(placed.obs_image + len(all_names))
        obs_point.append(placed.obs_point + sum(len(x) for x in pts_all))
        obs_mm.append(placed.obs_mm)
        all_names += placed.names
        C_all.append(placed.C)
        R_all.append(placed.R)
        pts_all.append(placed.points)
        excluded += placed.excluded
        dropped += placed.rays.dropped
        used_obs += placed.rays.used_obs
        for name, test in placed.rays.ray_tests.items():
            ray_tests.setdefault(name, test)
        for name, row in placed.ctrl_model.items():
            ctrl_model.setdefault(name, row)
        for name, row in placed.given_local.items():
            given_local.setdefault(name, row)
    # Check points (and control left out above) in the adjustment frame; a missing
    # component from the model point.
    others = [p for p in inputs.points if p.name in ctrl_model and p.name not in given_local]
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
            "images": all_names,
        },
        {
            "C": np.vstack(C_all),
            "R": np.concatenate(R_all),
            "points": np.vstack(pts_all),
            "obs_image": np.concatenate(obs_image).astype(np.int64),
            "obs_point": np.concatenate(obs_point).astype(np.int64),
            "obs_mm": np.vstack(obs_mm),
        },
    )


@dataclass
class _Placed:
    """A separate model of the SfM in the adjustment frame (:func:`_place_part`)."""

    names: list[str]
    C: np.ndarray
    R: np.ndarray
    points: np.ndarray
    obs_image: np.ndarray
    obs_point: np.ndarray
    obs_mm: np.ndarray
    rays: _Rays
    ctrl_model: dict[str, list[float]]
    given_local: dict[str, list[float]]
    excluded: list[dict[str, Any]]


def _place_part(
    ctx: StageContext,
    names: list[str],
    arr: dict[str, Any],
    frame: LocalFrame,
    ios: dict[str, Any],
    mm_px: dict[str, float],
    refined: dict[str, Any] | None,
) -> _Placed | None:
    """A separate model (its own arbitrary frame, no usable tie points with the block) put
    into the adjustment frame by its own control, as the block in steps 1-3: the control
    points measured in at least 2 of its images intersected in its frame, the robust
    similarity to their given coordinates, the datum judged; at least 3 control points that
    fix the datum (:func:`~service.photogrammetry.control.control_geometry_defect`,
    :func:`~service.photogrammetry.control.assess_datum`). Returns None, with the part named
    and the reason in the warnings, when its control cannot place it."""
    inputs = ctx.inputs
    index = {n: i for i, n in enumerate(names)}
    C, R = model_poses(arr)
    f = np.array([sfm_camera(ctx, n, refined).focal_mm for n in names])
    pp = np.array([sfm_camera(ctx, n, refined).principal_point_mm for n in names])
    oi, op = arr["obs_image"], arr["obs_point"]
    gsd_model = 1.0
    if len(oi):
        depth = np.einsum("kji,kj->ki", R[oi], arr["points"][op] - C[oi])[:, 2]
        px_f = np.array([mm_px[n] for n in names]) / f
        gsd_model = float(np.median(np.abs(depth) * px_f[oi]))
    label = f"a separate model of {len(names)} images ({', '.join(names)})"
    by_point: dict[str, list[Any]] = {}
    for o in inputs.observations:
        if o.image in index:
            by_point.setdefault(o.point, []).append(o)
    _same_spot(ctx, by_point)
    rays = _intersect_points(
        ctx, by_point, index, (C, R, f, pp), ios, mm_px, gsd_model, missing=lambda name: False
    )
    control = [p for p in inputs.points if p.role == "control" and p.name in rays.model_xyz]
    listed = ", ".join(p.name for p in control) or "none"

    def left_out(why: str) -> None:
        ctx.warnings.append(f"{label} was left out: {why}")

    if len(control) < 3:
        left_out(
            f"{len(control)} control point(s) measured in at least 2 of its images "
            f"({listed}), 3 needed to place it"
        )
        return None
    ts = np.array([_target_sigma(p) for p in control]).reshape(-1, 3)
    given = np.array(
        [[p.X, p.Y, np.nan if p.Z is None else p.Z] for p in control], dtype=float
    ).reshape(-1, 3)
    defect = control_geometry_defect(target=given, target_sigma=ts)
    if defect is not None:
        left_out(f"its control ({listed}) cannot place it: {defect}")
        return None
    src = np.array([rays.model_xyz[p.name] for p in control])
    src_sigma = np.array([rays.model_sigma[p.name] for p in control])
    up = R[:, :, 2].mean(axis=0)
    z0 = float(frame.from_local(enu=np.zeros((1, 3)))[0, 2])

    def local_of(z_fill: np.ndarray) -> np.ndarray:
        xyz = given.copy()
        xyz[:, 2] = np.where(np.isfinite(xyz[:, 2]), xyz[:, 2], z_fill)
        return frame.to_local(xyz=xyz)

    try:
        local = local_of(np.full(len(given), z0))
        rob = fit_similarity_robust(
            source=src, target=local, target_sigma=ts, source_sigma=src_sigma, up=up
        )
        if not np.all(np.isfinite(given[:, 2])):
            local = local_of(frame.from_local(enu=rob.fit.apply(src))[:, 2])
            rob = fit_similarity_robust(
                source=src, target=local, target_sigma=ts, source_sigma=src_sigma, up=up
            )
    except PhotogrammetryError as exc:
        left_out(f"no similarity from its control ({listed}): {exc}")
        return None
    fit, kept = rob.fit, rob.kept
    s, Rs, T = fit.scale, fit.rotation, fit.translation
    C_local = T + s * C @ Rs.T
    pts_local = T + s * arr["points"] @ Rs.T
    step = max(1, len(pts_local) // 2000)
    given_sig = ts[kept][np.isfinite(ts[kept])]
    assessment = assess_datum(
        fit=fit,
        target=np.where(np.isfinite(ts), local, np.nan)[kept],
        target_sigma=ts[kept],
        extent=np.vstack([C_local, pts_local[::step]]),
        tolerance_m=max(3.0 * float(np.median(given_sig)), 3.0 * gsd_model * s),
    )
    used = [p.name for p, u in zip(control, kept, strict=True) if u]
    if assessment.undetermined:
        left_out(f"its control ({', '.join(used)}) cannot place it: {assessment.reason}")
        return None
    excluded: list[dict[str, Any]] = []
    for e in (int(x) for x in rob.excluded):
        d = rob.residual[e]
        dist = float(np.linalg.norm(np.nan_to_num(d)))
        excluded.append(
            {
                "point": control[e].name,
                "gnss": False,
                "loo_residual_m": dist,
                "residual_m": [None if not np.isfinite(v) else float(v) for v in d],
                "sigma_m": float(np.sqrt(np.nansum(rob.sigma_residual[e] ** 2))),
                "statistic": float(rob.statistic[e]),
                "p_value": float(rob.p_value[e]),
            }
        )
        ctx.warnings.append(
            f"control point '{control[e].name}' excluded from the placing of {label}: its "
            f"given coordinates are {dist:.2f} m from where the others put it"
        )
    ctx.warnings.extend(
        _weak_messages(assessment, f"weak placing of {label} by its control", "its")
    )
    res = np.where(np.isfinite(ts[kept]), local[kept] - fit.apply(src[kept]), np.nan)
    rms = float(np.sqrt(np.nanmean(res**2)))
    ctx.warnings.append(
        f"{label} joined to the block through control points {', '.join(used)} "
        f"(similarity residuals {rms:.3f} m RMS)"
    )
    return _Placed(
        names=list(names),
        C=C_local,
        R=np.einsum("ij,kjl->kil", Rs, R),
        points=pts_local,
        obs_image=np.asarray(oi, dtype=np.int64),
        obs_point=np.asarray(op, dtype=np.int64),
        obs_mm=np.asarray(arr["obs_mm"]),
        rays=rays,
        ctrl_model={n: (T + s * Rs @ np.asarray(x)).tolist() for n, x in rays.model_xyz.items()},
        given_local={p.name: row.tolist() for p, row in zip(control, local, strict=True)},
        excluded=excluded,
    )


@dataclass
class _Rays:
    """The control and check points intersected in one model (:func:`_intersect_points`)."""

    dropped: list[dict[str, Any]]
    ray_tests: dict[str, dict[str, Any]]
    model_xyz: dict[str, list[float]]
    model_sigma: dict[str, float]
    used_obs: list[dict[str, Any]]


def _intersect_points(
    ctx: StageContext,
    by_point: dict[str, list[Any]],
    index: dict[str, int],
    model: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    ios: dict[str, Any],
    mm_px: dict[str, float],
    gsd_model: float,
    missing: Callable[[str], bool] = lambda name: True,
) -> _Rays:
    """Step 1 of the module docstring in one model (projection centres ``C``, rotations
    ``R``, focal lengths and principal points of the images ``index``, model units);
    ``missing(name)`` says whether a point measured in fewer than 2 of its images is named
    as left out."""
    C, R, f, pp = model
    dropped: list[dict[str, Any]] = []
    ray_tests: dict[str, dict[str, Any]] = {}
    model_xyz: dict[str, list[float]] = {}
    model_sigma: dict[str, float] = {}
    used_obs: list[dict[str, Any]] = []
    for p in ctx.inputs.points:
        obs = by_point.get(p.name, [])
        label = f"{p.role} point '{p.name}'"
        if len({o.image for o in obs}) < 2:
            if not missing(p.name):
                continue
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
            if res_px[j] <= ctx.options.control_observation_tolerance_px:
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
    return _Rays(dropped, ray_tests, model_xyz, model_sigma, used_obs)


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
