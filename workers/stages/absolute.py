"""Stage 6, absolute: the control points into the model, the model into the adjustment frame.

1. Each control and check point's image measurements (pixels -> ideal mm by stage 2) are
   intersected with the SfM poses (service.photogrammetry.intersection). Before that every
   measurement is tested against the others of its point: with three or more, the one farthest
   from the intersection of the rest is dropped while it is more than
   ``control_observation_tolerance_px`` off (PITFALLS.md: mislabelled measurements are common),
   and named.
2. The 7-parameter similarity model -> adjustment frame (service.photogrammetry.similarity3d,
   per-component weights for xy- or z-only control) from the control points, made robust by
   leave-one-out: the point whose prediction from all others is worst is excluded while it is
   off by more than ``max(control_tolerance_m, 3 GSD)`` + 5 robust sigmas of the others, and
   named. Smaller errors are left to the adjustment's data snooping.
3. The adjustment frame is a local ENU frame at the control's centre (service.crs.LocalFrame).

With fewer than 3 control points and GNSS positions of 3 or more oriented images, the same
robust similarity maps the model's projection centres onto the GNSS positions instead.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.crs import LocalFrame
from service.photogrammetry.errors import PhotogrammetryError
from service.photogrammetry.intersection import intersect
from service.photogrammetry.rotation import rotation_from_cam_from_world
from service.photogrammetry.similarity3d import fit_similarity3d

from ..errors import InputError, StageFailed
from ..pipeline import StageContext
from .interior import interior_orientations


def model_poses(arrays: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Projection centres ``C = -R_cw^T t`` and image-to-model rotations of the SfM model."""
    R_cw, t = arrays["R_cw"], arrays["t"]
    C = -np.einsum("kji,kj->ki", R_cw, t)
    return C, rotation_from_cam_from_world(R_cw)


def _weights(components: str, sxy: float, sz: float) -> list[float]:
    wxy = 1.0 / sxy**2 if "x" in components else 0.0
    wz = 1.0 / sz**2 if "z" in components else 0.0
    return [wxy, wxy, wz]


def absolute(ctx: StageContext) -> None:
    inputs = ctx.inputs
    opts = ctx.options
    meta, arr = ctx.load("sfm")
    names: list[str] = meta["images"]
    index = {n: i for i, n in enumerate(names)}
    C, R = model_poses(arr)
    # Each image's own camera (BlockInputs.camera_of): f and principal point per image.
    f = np.array([inputs.camera_of(n).focal_mm for n in names])
    pp = np.array([inputs.camera_of(n).principal_point_mm for n in names])
    ios = interior_orientations(ctx)
    interior_meta = ctx.load("interior")[0]["images"]
    mm_px = {n: float(interior_meta[n]["mm_per_px"]) for n in names}

    # 1. Intersect every measured control/check point in the model, testing each measurement.
    by_point: dict[str, list[Any]] = {}
    for o in inputs.observations:
        if o.image in index:
            by_point.setdefault(o.point, []).append(o)
    dropped: list[dict[str, Any]] = []
    model_xyz: dict[str, list[float]] = {}
    used_obs: list[dict[str, Any]] = []
    for p in inputs.points:
        obs = by_point.get(p.name, [])
        if len({o.image for o in obs}) < 2:
            ctx.warnings.append(
                f"{p.role} point '{p.name}' is measured in {len(obs)} oriented image(s): "
                "outside the block or not measured; left out"
            )
            continue
        while True:
            xy = np.vstack([ios[o.image].pixel_to_ideal_mm([[o.col, o.row]]) for o in obs])
            ii = np.array([index[o.image] for o in obs])
            try:
                res = intersect(
                    image_mm=xy,
                    point_index=np.zeros(len(obs), dtype=np.int64),
                    image_index=ii,
                    position=C,
                    rotation=R,
                    focal_mm=f,
                    principal_point_mm=pp,
                )
            except PhotogrammetryError as exc:
                ctx.warnings.append(f"{p.role} point '{p.name}': {exc}; left out")
                obs = []
                break
            err_px = np.hypot(*res.residuals.T) / np.array([mm_px[o.image] for o in obs])
            worst = int(np.argmax(err_px))
            if len(obs) >= 3 and err_px[worst] > opts.control_observation_tolerance_px:
                bad = obs.pop(worst)
                dropped.append(
                    {"image": bad.image, "point": p.name, "residual_px": float(err_px[worst])}
                )
                ctx.warnings.append(
                    f"measurement of '{p.name}' in image '{bad.image}' dropped: "
                    f"{err_px[worst]:.1f} px from the intersection of the others"
                )
                continue
            break
        if obs:
            model_xyz[p.name] = res.points[0].tolist()
            used_obs += [
                {
                    "image": o.image,
                    "point": o.point,
                    "col": o.col,
                    "row": o.row,
                    "sigma_px": o.sigma_px,
                }
                for o in obs
            ]

    control = [p for p in inputs.points if p.role == "control" and p.name in model_xyz]
    gnss = [n for n in names if n in inputs.approximate]
    use_gnss = len(control) < 3 and len(gnss) >= 3
    if len(control) < 3 and not use_gnss:
        raise InputError(
            f"control: only {len(control)} control point(s) can be intersected in the oriented "
            f"images and {len(gnss)} oriented image(s) have GNSS positions; at least 3 of "
            "either are needed",
            stage="absolute",
            code="too_few_control",
        )
    # 3. The adjustment frame at the centre of the control (or of the GNSS positions).
    crs = inputs.project_crs()
    if use_gnss:
        # From the GNSS positions of the projection centres instead (the same similarity).
        apx = [inputs.approximate[n] for n in gnss]
        given = np.array([[a.X, a.Y, a.Z] for a in apx])
        src = C[[index[n] for n in gnss]]
        W = np.array([[1.0 / a.sigma_position_m**2] * 3 for a in apx])
        labels = [f"GNSS position of image '{n}'" for n in gnss]
        keys = list(gnss)
    else:
        given = np.array([[p.X, p.Y, p.Z] for p in control])
        src = np.array([model_xyz[p.name] for p in control])
        W = np.array([_weights(p.components, p.sigma_xy_m, p.sigma_z_m) for p in control])
        labels = [f"control point '{p.name}'" for p in control]
        keys = [p.name for p in control]
    frame = LocalFrame.create(crs=crs, centre=given.mean(axis=0))
    if frame.ballpark_vertical:
        ctx.warnings.extend(frame.notes)
    local = frame.to_local(xyz=given)

    # 2. Robust similarity by leave-one-out. A good point's prediction from the others is off
    # by the SfM model's own deformation, about a GSD: the tolerance is never below 3 GSD.
    first = fit_similarity3d(source=src, target=local, weights=W)
    height = float(np.median(first.apply(C)[:, 2]) - np.median(first.apply(arr["points"])[:, 2]))
    gsd = float(np.median([mm_px[n] / f[index[n]] for n in names])) * abs(height)
    tolerance = max(opts.control_tolerance_m, 3.0 * gsd)
    keep = np.ones(len(given), dtype=bool)
    excluded: list[dict[str, Any]] = []
    while keep.sum() > 3:
        idx = np.flatnonzero(keep)
        loo = np.zeros(len(idx))
        for a, j in enumerate(idx):
            rest = idx[idx != j]
            try:
                fit = fit_similarity3d(source=src[rest], target=local[rest], weights=W[rest])
            except PhotogrammetryError:
                loo[a] = 0.0
                continue
            d = (fit.apply(src[j : j + 1])[0] - local[j]) * (W[j] > 0)
            loo[a] = float(np.linalg.norm(d))
        worst_k = int(np.argmax(loo))
        others = np.delete(loo, worst_k)
        spread = 1.4826 * float(np.median(np.abs(others - np.median(others))))
        if loo[worst_k] <= tolerance + 5 * spread:
            break
        bad = int(idx[worst_k])
        keep[bad] = False
        excluded.append(
            {"point": keys[bad], "gnss": use_gnss, "loo_residual_m": float(loo[worst_k])}
        )
        ctx.warnings.append(
            f"{labels[bad]} excluded from the datum: its given coordinates are "
            f"{loo[worst_k]:.2f} m from where the others put it"
        )
    try:
        fit = fit_similarity3d(source=src[keep], target=local[keep], weights=W[keep])
    except PhotogrammetryError as exc:
        raise StageFailed(f"control: {exc}", stage="absolute") from exc
    s, Rs, T = fit.scale, fit.rotation, fit.translation
    C_local = T + s * C @ Rs.T
    R_local = np.einsum("ij,kjl->kil", Rs, R)
    pts_local = T + s * arr["points"] @ Rs.T
    ctrl_model = {n: (T + s * Rs @ np.asarray(x)).tolist() for n, x in model_xyz.items()}
    ctx.save(
        {
            "frame_centre": given.mean(axis=0).tolist(),
            "scale": s,
            "similarity_residuals_m": {
                key: fit.residuals[i].tolist()
                for i, key in enumerate(x for x, k in zip(keys, keep, strict=True) if k)
            },
            "datum": "gnss" if use_gnss else "control",
            "excluded_control": excluded,
            "dropped_observations": dropped,
            "control_observations": used_obs,
            "points_initial": ctrl_model,
        },
        {"C": C_local, "R": R_local, "points": pts_local},
    )
