"""Stages 3-5, features, matching and sfm: pycolmap through :mod:`workers.colmap`.

COLMAP works here in *ideal* geometry: after SIFT extraction on the real pixels, every
keypoint is mapped through its image's exact interior orientation (fiducial transform and
distortion, stage 2) to ideal image mm and written back as pixels of a *virtual* distortion-
free pinhole image of the same size, ``col = x'/p + W/2``, ``row = H/2 - y'/p`` (``p`` the
image's mean scan pixel), with the camera ``PINHOLE(f/p, f/p, W/2 + x0/p, H/2 - y0/p)`` held
fixed: one COLMAP camera per image (its own camera's f and principal point, its own scan
pixel), so a block of several cameras needs nothing more. COLMAP's geometric verification,
mapping and its poses are then exact in our image frame (CONVENTIONS.md:
``R = R_cw^T diag(1, -1, -1)``), whatever the scan's rotation, shrinkage or the lens
distortion; only the approximation-free conversion back to mm remains.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.crs import LocalFrame

from .. import colmap
from ..errors import StageFailed
from ..pipeline import StageContext
from .interior import interior_orientations


def _virtual(ctx: StageContext) -> dict[str, dict[str, float]]:
    meta = ctx.load("interior")[0]["images"]
    out = {}
    for name, e in meta.items():
        cam = ctx.inputs.camera_of(name)
        p = float(e["mm_per_px"])
        w, h = int(e["width"]), int(e["height"])
        x0, y0 = cam.principal_point_mm
        out[name] = {
            "p": p,
            "w": w,
            "h": h,
            "fx": cam.focal_mm / p,
            "cx": w / 2 + x0 / p,
            "cy": h / 2 - y0 / p,
        }
    return out


def _colmap_camera(v: dict[str, float]) -> colmap.ColmapCamera:
    return colmap.ColmapCamera(
        model="PINHOLE",
        width=int(v["w"]),
        height=int(v["h"]),
        params=(v["fx"], v["fx"], v["cx"], v["cy"]),
    )


def features(ctx: StageContext) -> None:
    inputs = ctx.inputs
    virt = _virtual(ctx)
    db = ctx.workdir / "colmap" / "database.db"
    db.parent.mkdir(parents=True, exist_ok=True)
    db.unlink(missing_ok=True)  # a half-written database of an interrupted run
    images = [
        colmap.ImageInput(
            name=name,
            path=inputs.image_dir / name,
            camera_key=name,
            mask_path=ctx.workdir / "masks" / f"{name}.png",
        )
        for name in inputs.images
    ]
    cameras = {name: _colmap_camera(virt[name]) for name in inputs.images}
    m = ctx.options.matching
    report = colmap.extract_features(
        database_path=db,
        image_dir=inputs.image_dir,
        images=images,
        cameras=cameras,
        options=colmap.FeatureOptions(max_image_size=m.max_image_size, max_features=m.max_features),
        cancel=ctx.cancelled,
        progress=lambda done, total: ctx.report_progress(
            0.8 * done / total, f"{done} of {total} images extracted"
        ),
    )
    ctx.report_progress(0.8, "keypoints to the interior orientation")
    ios = interior_orientations(ctx)

    def to_virtual(name: str) -> Any:
        io = ios[name]
        v = virt[name]

        def fn(px: np.ndarray) -> np.ndarray:
            mm = io.pixel_to_ideal_mm(px)
            return np.column_stack([mm[:, 0] / v["p"] + v["w"] / 2, v["h"] / 2 - mm[:, 1] / v["p"]])

        return fn

    colmap.transform_keypoints(
        database_path=db, transforms={name: to_virtual(name) for name in inputs.images}
    )
    ctx.save({"keypoints": dict(report.keypoints), "virtual": virt})


def spatial_positions(ctx: StageContext) -> dict[str, list[float]] | None:
    """Every image's GNSS position (approximate.csv) in a local east-north-up frame at their
    mean (service.crs.LocalFrame: metres, so that distances are true distances whatever the
    project CRS), or None when an image has none; the missing images are named in a warning.
    """
    inputs = ctx.inputs
    missing = [n for n in inputs.images if n not in inputs.approximate]
    if missing:
        shown = ", ".join(missing[:10]) + (
            f" and {len(missing) - 10} more" if len(missing) > 10 else ""
        )
        ctx.warnings.append(
            f"matching strategy 'spatial' needs a GNSS position (approximate.csv) of every "
            f"image; {len(missing)} of {len(inputs.images)} have none ({shown}): "
            "matched exhaustively instead"
        )
        return None
    xyz = np.array([[a.X, a.Y, a.Z] for a in (inputs.approximate[n] for n in inputs.images)])
    frame = LocalFrame.create(crs=inputs.project_crs(), centre=xyz.mean(axis=0))
    local = frame.to_local(xyz=xyz)
    return {n: local[i].tolist() for i, n in enumerate(inputs.images)}


def matching(ctx: StageContext) -> None:
    """Pairs exhaustive, sequential (file name order: synth and most scanners name the images
    strip by strip) or spatial: each image with its ``spatial_neighbours`` nearest images by
    GNSS position. Spatial without a position for every image falls back to exhaustive with a
    warning: a surveyor asking for spatial matching wants the block oriented, and exhaustive
    pairs find every overlap that spatial pairs would (only slower), whereas an error would
    stop a job that can succeed."""
    db = ctx.workdir / "colmap" / "database.db"
    m = ctx.options.matching
    strategy = m.strategy
    positions = spatial_positions(ctx) if strategy == "spatial" else None
    if strategy == "spatial" and positions is None:
        strategy = "exhaustive"
    report = colmap.match(
        database_path=db,
        strategy=strategy,
        options=colmap.MatchOptions(
            overlap=m.sequential_overlap,
            max_neighbours=m.spatial_neighbours,
            max_pair_distance=m.spatial_max_distance_m,
        ),
        order=list(ctx.inputs.images),
        positions=positions,
        cancel=ctx.cancelled,
        progress=lambda done, total: ctx.report_progress(
            done / total, f"{done} of {total} pairs matched"
        ),
    )
    for name in report.isolated_images:
        ctx.warnings.append(f"image '{name}' overlaps no other image (no verified pair)")
    ctx.save(
        {
            "strategy": strategy,
            "pairs_tried": report.pairs_tried,
            "pairs_verified": report.pairs_verified,
        }
    )


def sfm(ctx: StageContext) -> None:
    db = ctx.workdir / "colmap" / "database.db"
    out_dir = ctx.workdir / "colmap" / "sparse"
    rec = colmap.reconstruct(
        database_path=db,
        image_dir=ctx.inputs.image_dir,
        output_dir=out_dir,
        options=colmap.MapperOptions(min_points_per_image=ctx.options.min_points_per_image),
        cancel=ctx.cancelled,
    )
    for name, reason in rec.unregistered.items():
        ctx.warnings.append(f"image '{name}' not oriented: {reason}")
    for other in rec.other_models:
        ctx.warnings.append(
            f"a separate model of {len(other)} images was left out: {', '.join(other)}"
        )
    names = list(rec.image_names)
    if len(names) < 2:
        raise StageFailed(
            "fewer than 2 images oriented by the structure from motion",
            stage="sfm",
            code="sfm_failed",
        )
    ctx.warnings.extend(rec.warnings)
    virt = ctx.load("features")[0]["virtual"]
    # Observations of the tie points in ideal image mm (the virtual pixels mapped back).
    p = np.array([virt[n]["p"] for n in names])
    w = np.array([virt[n]["w"] for n in names])
    h = np.array([virt[n]["h"] for n in names])
    # One observation per point and image (COLMAP tracks may repeat an image, PITFALLS.md),
    # and only points still seen from two images.
    tp, ti, tk = rec.track_point, rec.track_image, rec.track_keypoint
    _, first = np.unique(tp * len(names) + ti, return_index=True)
    keep = np.zeros(len(tp), dtype=bool)
    keep[first] = True
    n_img = np.bincount(tp[keep], minlength=len(rec.xyz))
    keep &= n_img[tp] >= 2
    if (~keep).any():
        ctx.warnings.append(
            f"{int((~keep).sum())} repeated or single-image tie observations left out"
        )
    tp, ti, tk = tp[keep], ti[keep], tk[keep]
    xy = np.zeros((len(ti), 2))
    for k, name in enumerate(names):
        sel = ti == k
        xy[sel] = rec.images[name].keypoints[tk[sel]]
    obs_mm = np.column_stack([(xy[:, 0] - w[ti] / 2) * p[ti], (h[ti] / 2 - xy[:, 1]) * p[ti]])
    ctx.save(
        {"images": names},
        {
            "R_cw": np.asarray([rec.images[n].R_cw for n in names]),
            "t": np.asarray([rec.images[n].t for n in names]),
            "points": np.asarray(rec.xyz),
            "obs_image": np.asarray(ti, dtype=np.int64),
            "obs_point": np.asarray(tp, dtype=np.int64),
            "obs_mm": obs_mm,
        },
    )
