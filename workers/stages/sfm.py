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

A camera without a protocol (``CameraCalibration.approximate``, e.g. from EXIF) is the
exception: its distortion is unknown, so its keypoints stay as measured and its images share
ONE COLMAP camera (:data:`APPROXIMATE_MODEL`, started from the approximate f and principal
point with zero distortion) that COLMAP's mapping refines in every bundle adjustment (a
consumer lens held to a pinhole bends the block, PITFALLS.md). After the mapping that camera
is converted into ours (:func:`service.photogrammetry.colmap_camera.calibration_from_colmap`:
f in mm at the given pixel size, principal point, Brown K1, K2 and, for OPENCV, P1, P2), saved
as ``SfmOutput.refined_cameras[camera name]`` (``CameraCalibration.to_dict()``, still marked
approximate), and the tie observations of its images are given in ideal mm of that refined
camera (its distortion removed), so that the adjustment can start there.

Output of the sfm stage: meta ``images`` and arrays ``R_cw``, ``t``, ``points``,
``obs_image``, ``obs_point``, ``obs_mm`` of the kept model; every other model COLMAP built that
shares no usable tie points with it (:attr:`workers.colmap.Reconstruction.parts`: a strip end
whose only link is too weak to match) as meta ``parts[k - 1]["images"]`` and the same arrays
prefixed ``part<k>_`` (its own arbitrary frame), for the absolute stage to place by control.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from service.crs import LocalFrame
from service.photogrammetry.calibration import CameraCalibration
from service.photogrammetry.colmap_camera import (
    calibration_from_colmap,
    colmap_params_from_calibration,
)
from service.photogrammetry.distortion import ColmapModel, distortion_from_calibration
from service.photogrammetry.interior import InteriorOrientation
from service.photogrammetry.tracks import seen_in_two_images

from .. import colmap
from ..context import StageContext
from ..errors import StageFailed
from ..outputs import (
    FeaturesOutput,
    InteriorOutput,
    MatchingOutput,
    ModelArrays,
    SfmOutput,
    SfmPart,
)
from .interior import interior_orientations

#: The COLMAP model refined for a camera without a protocol: OPENCV (k1, k2 and the
#: decentring p1, p2; one f per axis, whose ratio our model leaves out and the conversion
#: reports). Synthetic consumer blocks (2 x 4 images of 1000 x 750 px, barrel distortion of
#: 12 px at the corner, decentring of 0.5 px, EXIF f 1 % off, principal point 4 px off): the
#: distortion found to 0.15-0.6 px (max over the frame), the reprojection error 0.11-0.14 px
#: as with the true camera held fixed, where the EXIF pinhole gave 0.12-0.16 px and a bent
#: model (projection centres 6.4 GSD off the truth after a similarity, against 0.09 GSD with
#: the true camera and 0.27-0.43 GSD with this one). Without the decentring terms the
#: principal point takes their place: RADIAL 3.2 px off, distortion 5.9 px off at worst,
#: centres 4.5 GSD; SIMPLE_RADIAL 3.4 px, 6.5 px, 4.8 GSD (OPENCV: 0.26 px, 0.15 px, 0.27 GSD;
#: all with the principal point refined, the same block).
APPROXIMATE_MODEL: ColmapModel = "OPENCV"
#: Whether COLMAP refines the focal length and the principal point of such a camera too (the
#: distortion it always refines). On a nadir block f is not determined by the images: with
#: every camera looking down, f (1 + e) and a model stretched by (1 + e) in depth give the same
#: pixels, and only the small tilts tell them apart. Refined, f moved by +3.5 % (30 m relief)
#: and +13 % (100 m) from an EXIF value 1 % off (synthetic consumer blocks, 2 x 4 images);
#: held at the EXIF value it is left to the adjustment, where control heights and its prior
#: determine it. The principal point is found (0.26-0.36 px off on the same blocks, from 4 px
#: off at the start) and leaving it at the sensor centre cost 2.4-3.6 GSD at the centres.
REFINE_FOCAL_LENGTH = False
REFINE_PRINCIPAL_POINT = True


def _approximate_camera(ctx: StageContext, name: str) -> CameraCalibration | None:
    """The image's camera if it has no protocol (digital, fields marked approximate)."""
    cam = ctx.inputs.camera_of(name)
    return cam if cam.is_approximate and cam.kind == "digital" else None


def _with_size(cam: CameraCalibration, width: int, height: int) -> CameraCalibration:
    if cam.sensor_px is None:
        return dataclasses.replace(cam, sensor_px=(int(width), int(height)))
    if tuple(cam.sensor_px) != (int(width), int(height)):
        raise StageFailed(
            f"camera {cam.name!r}: sensor_px {cam.sensor_px[0]} x {cam.sensor_px[1]} but its "
            f"images are {width} x {height} px",
            stage="features",
            code="bad_input",
        )
    return cam


def _virtual(ctx: StageContext) -> dict[str, dict[str, float]]:
    meta = ctx.output(InteriorOutput).images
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
    db = ctx.paths.colmap_database
    db.parent.mkdir(parents=True, exist_ok=True)
    db.unlink(missing_ok=True)  # a half-written database of an interrupted run
    images = [
        colmap.ImageInput(
            name=name,
            path=inputs.image_dir / name,
            camera_key=name,
            mask_path=ctx.paths.mask(name),
        )
        for name in inputs.images
    ]
    cameras = {name: _colmap_camera(virt[name]) for name in inputs.images}
    # Cameras without a protocol: one COLMAP camera per camera, refined in the mapping.
    approximate: dict[str, str] = {}  # image -> camera name
    for k, name in enumerate(inputs.images):
        cam = _approximate_camera(ctx, name)
        if cam is None:
            continue
        cam_name = inputs.image_camera[name]
        key = f"camera:{cam_name}"
        approximate[name] = cam_name
        images[k] = dataclasses.replace(images[k], camera_key=key)
        cameras.pop(name)
        if key not in cameras:
            v = virt[name]
            sized = _with_size(cam, int(v["w"]), int(v["h"]))
            cameras[key] = colmap.ColmapCamera(
                model=APPROXIMATE_MODEL,
                width=int(v["w"]),
                height=int(v["h"]),
                params=colmap_params_from_calibration(
                    calibration=dataclasses.replace(sized, radial_distortion=None, decentring=None),
                    model=APPROXIMATE_MODEL,
                ),
            )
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
        database_path=db,
        transforms={name: to_virtual(name) for name in inputs.images if name not in approximate},
    )
    refine = sorted({int(report.camera_ids[f"camera:{c}"]) for c in approximate.values()})
    ctx.save_output(
        FeaturesOutput(
            keypoints=dict(report.keypoints),
            virtual=virt,
            approximate_images=approximate,
            refine_camera_ids=refine,
        )
    )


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
    db = ctx.paths.colmap_database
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
    ctx.save_output(
        MatchingOutput(
            strategy=strategy,
            pairs_tried=report.pairs_tried,
            pairs_verified=report.pairs_verified,
        )
    )


def sfm(ctx: StageContext) -> None:
    db = ctx.paths.colmap_database
    out_dir = ctx.paths.colmap_models
    features = ctx.output(FeaturesOutput)
    approximate = dict(features.approximate_images)
    rec = colmap.reconstruct(
        database_path=db,
        image_dir=ctx.inputs.image_dir,
        output_dir=out_dir,
        options=colmap.MapperOptions(
            min_points_per_image=ctx.options.min_points_per_image,
            refine_cameras=tuple(int(c) for c in features.refine_camera_ids),
            refine_focal_length=REFINE_FOCAL_LENGTH,
            refine_principal_point=REFINE_PRINCIPAL_POINT,
        ),
        cancel=ctx.cancelled,
    )
    for name, where in rec.joined.items():
        ctx.warnings.append(
            f"image '{name}' joined to the block by a second mapping with lower thresholds "
            f"({where})"
        )
    in_parts = {n for part in rec.parts for n in part.image_names}
    for name, reason in rec.unregistered.items():
        if name not in in_parts:
            ctx.warnings.append(f"image '{name}' not oriented: {reason}")
    for other in rec.other_models:
        if not in_parts & set(other):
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
    virt = features.virtual
    refined = _refined_cameras(ctx, rec, names, approximate)
    model, n_out = _model_arrays(rec, virt, refined, approximate)
    if n_out:
        ctx.warnings.append(f"{n_out} repeated or single-image tie observations left out")
    for cam_name, (_cal, _io, note) in refined.items():
        ctx.warnings.append(f"camera '{cam_name}' (no protocol) refined by COLMAP: {note}")
    # The separate models, each in its own frame: for a join through control (absolute).
    parts = []
    for part in rec.parts:
        part_model, _ = _model_arrays(part, virt, refined, approximate)
        parts.append(SfmPart(list(part.image_names), part_model))
        ctx.warnings.append(
            f"a separate model of {len(part.image_names)} images "
            f"({', '.join(part.image_names)}) shares no usable tie points with the block: "
            "kept in its own frame for a join through control"
        )
    ctx.save_output(
        SfmOutput(
            images=names,
            model=model,
            refined_cameras={c: v[0].to_dict() for c, v in refined.items()},
            refined_camera_model=APPROXIMATE_MODEL if refined else None,
            joined=dict(rec.joined),
            mean_reprojection_error_px=rec.mean_reprojection_error,
            parts=parts,
        )
    )


def _model_arrays(
    rec: colmap.Reconstruction,
    virt: dict[str, dict[str, float]],
    refined: dict[str, tuple[CameraCalibration, InteriorOrientation, str]],
    approximate: dict[str, str],
) -> tuple[ModelArrays, int]:
    """The sfm stage's arrays of one model (:class:`~workers.outputs.ModelArrays`; the tie
    observations in ideal image mm: the virtual pixels mapped back, or through the refined
    camera for a camera without a protocol), and the number of repeated or single-image
    observations left out."""
    names = list(rec.image_names)
    p = np.array([virt[n]["p"] for n in names])
    w = np.array([virt[n]["w"] for n in names])
    h = np.array([virt[n]["h"] for n in names])
    # One observation per point and image (COLMAP tracks may repeat an image, PITFALLS.md),
    # and only points still seen from two images.
    tp, ti, tk = rec.track_point, rec.track_image, rec.track_keypoint
    keep, _ = seen_in_two_images(tp, ti, len(rec.xyz))
    tp, ti, tk = tp[keep], ti[keep], tk[keep]
    xy = np.zeros((len(ti), 2))
    for k, name in enumerate(names):
        sel = ti == k
        xy[sel] = rec.images[name].keypoints[tk[sel]]
    obs_mm = np.column_stack([(xy[:, 0] - w[ti] / 2) * p[ti], (h[ti] / 2 - xy[:, 1]) * p[ti]])
    for k, name in enumerate(names):
        if name in approximate and approximate[name] in refined:
            sel = ti == k
            obs_mm[sel] = refined[approximate[name]][1].pixel_to_ideal_mm(xy[sel])
    model = ModelArrays(
        R_cw=np.asarray([rec.images[n].R_cw for n in names]),
        t=np.asarray([rec.images[n].t for n in names]),
        points=np.asarray(rec.xyz),
        obs_image=np.asarray(ti, dtype=np.int64),
        obs_point=np.asarray(tp, dtype=np.int64),
        obs_mm=obs_mm,
    )
    return model, int((~keep).sum())


def _refined_cameras(
    ctx: StageContext,
    rec: colmap.Reconstruction,
    names: list[str],
    approximate: dict[str, str],
) -> dict[str, tuple[CameraCalibration, InteriorOrientation, str]]:
    """Each refined COLMAP camera in our convention, with the interior orientation of its
    images (pixel -> ideal mm) and a line for the warnings."""
    out: dict[str, tuple[CameraCalibration, InteriorOrientation, str]] = {}
    for name in names:
        cam_name = approximate.get(name)
        if cam_name is None or cam_name in out:
            continue
        cc = rec.images[name].camera
        given = _with_size(ctx.inputs.cameras[cam_name], cc.width, cc.height)
        conv = calibration_from_colmap(
            model=cc.model, params=cc.params, width=cc.width, height=cc.height, base=given
        )
        cal = conv.calibration
        assert cal.pixel_size_um is not None
        pix = cal.pixel_size_um / 1000.0
        dist = distortion_from_calibration(calibration=cal, interpolation=None)
        io = InteriorOrientation.digital(
            width=cc.width,
            height=cc.height,
            pixel_size_mm=pix,
            principal_point_mm=cal.principal_point_mm,
            distortion=dist,
        )
        corner = np.array([[cc.width / 2 * pix, cc.height / 2 * pix]])
        ideal = np.asarray(dist.to_ideal(corner - np.asarray(cal.principal_point_mm)))
        shift_px = float(np.hypot(*(corner - np.asarray(cal.principal_point_mm) - ideal)[0]) / pix)
        note = (
            f"f {given.focal_mm:.4f} -> {cal.focal_mm:.4f} mm "
            f"({100 * (cal.focal_mm / given.focal_mm - 1):+.2f} %), principal point "
            f"({cal.principal_point_mm[0]:+.4f}, {cal.principal_point_mm[1]:+.4f}) mm, "
            f"distortion {shift_px:.1f} px at the corner ({APPROXIMATE_MODEL})"
        )
        if conv.max_error_px > 0.01:
            note += f"; fy/fx {conv.aspect:.6f} left out ({conv.max_error_px:.3f} px)"
        out[cam_name] = (cal, io, note)
    return out
