"""Stage 2, interior: per image, pixel -> ideal image mm, and the feature mask.

Film: the fiducial marks are detected (or taken from fiducials.csv; after the first scan of a
camera whose marks were all found with one template, only that template is tried, and all
again should a mark be missing), the 2D transform fitted
with named rejections (service.photogrammetry.interior.fit_interior); digital: the pixel size.
The distortion model is the protocol's (service.photogrammetry.distortion); each image
through its own camera's protocol (BlockInputs.camera_of). Saved per image:
the InteriorOrientation (to_dict), the fiducial report, and a mask file for extraction.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from service.photogrammetry.calibration import CameraCalibration
from service.photogrammetry.distortion import distortion_from_calibration
from service.photogrammetry.errors import PhotogrammetryError
from service.photogrammetry.interior import (
    FiducialDetection,
    FiducialMark,
    InteriorOrientation,
    as_window_reader,
    detect_fiducials,
    feature_mask,
    fit_interior,
)

from ..errors import StageFailed
from ..pipeline import StageContext
from ..store import atomic_write_bytes


def distortion_of(camera: CameraCalibration, ctx: StageContext) -> Any:
    o = ctx.options.interior
    return distortion_from_calibration(
        calibration=camera, interpolation=o.distortion_interpolation, use=o.distortion_use
    )


def distortions(ctx: StageContext) -> dict[str, Any]:
    """The distortion model of every camera of the block, by camera name."""
    return {name: distortion_of(cam, ctx) for name, cam in ctx.inputs.cameras.items()}


def interior_orientations(ctx: StageContext) -> dict[str, InteriorOrientation]:
    """The saved interior orientation of every image (for later stages): one read of the
    stage's output and one distortion model per camera."""
    meta, _ = ctx.load("interior")
    dist = distortions(ctx)
    cam_of = ctx.inputs.image_camera
    return {
        name: InteriorOrientation.from_dict(e["interior"], distortion=dist[cam_of[name]])
        for name, e in meta["images"].items()
    }


def _learned_mark(detection: FiducialDetection) -> FiducialMark | None:
    """The mark template that found every mark of a scan (at least 4): all of one kind and
    polarity, else None."""
    found = [(d.kind, d.polarity) for d in detection.diagnostics if d.found]
    kinds = set(found)
    if len(found) < 4 or len(kinds) != 1:
        return None
    kind, polarity = kinds.pop()
    if kind is None or polarity is None:
        return None
    return FiducialMark(kind=kind, polarity=polarity)


def _detect(
    img: np.ndarray, cam: CameraCalibration, o: Any, mark: FiducialMark | None
) -> FiducialDetection:
    """The fiducial marks of one scan. With ``mark`` (the template that found all marks of an
    earlier scan of the same camera) only that template is tried (a sixth of the default
    search: three kinds in both polarities); should a mark be missing then, the scan is
    searched again with every template."""
    reader = as_window_reader(img)
    if mark is not None:
        detection = detect_fiducials(
            reader, fiducials_mm=cam.fiducials_mm, scan_rotation_deg=o.scan_rotation_deg, mark=mark
        )
        if not detection.missing:
            return detection
    return detect_fiducials(
        reader, fiducials_mm=cam.fiducials_mm, scan_rotation_deg=o.scan_rotation_deg
    )


def interior(ctx: StageContext) -> None:
    inputs = ctx.inputs
    sizes = ctx.load("ingest")[0]["sizes"]
    dist = distortions(ctx)
    o = ctx.options.interior
    out: dict[str, Any] = {}
    mask_dir = ctx.workdir / "masks"
    mask_dir.mkdir(parents=True, exist_ok=True)
    marks_of: dict[str, FiducialMark] = {}  # camera name -> its learned mark template
    for i, name in enumerate(inputs.images):
        ctx.check_cancel()
        w, h = sizes[name]
        cam = inputs.camera_of(name)
        distortion = dist[inputs.image_camera[name]]
        entry: dict[str, Any] = {"width": w, "height": h, "camera": inputs.image_camera[name]}
        if cam.kind == "film":
            marks = inputs.fiducials.get(name)
            if marks is None:
                img = cv2.imread(str(inputs.image_dir / name), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    raise StageFailed(f"images/{name}: not readable", stage="interior")
                cam_name = inputs.image_camera[name]
                detection = _detect(img, cam, o, marks_of.get(cam_name))
                if cam_name not in marks_of:
                    learned = _learned_mark(detection)
                    if learned is not None:
                        marks_of[cam_name] = learned
                marks = dict(detection)
                if detection.missing:
                    ctx.warnings.append(f"image '{name}': {detection.describe_missing()}")
                estimated = detection.pixel_size_mm
            else:
                estimated = None
            # The nominal scan pixel (the film format over the scan) when not estimated.
            scan_mm = float(estimated) if estimated else 230.0 / max(w, h)
            # A mark is rejected when it is off by more than the threshold, which is never
            # below a quarter pixel: sub-pixel detection on a coarse scan is good to about
            # 0.05-0.15 px, and 10 um is less than that above 60 um per pixel.
            threshold_mm = max(o.fiducial_threshold_um / 1000.0, 0.25 * scan_mm)
            try:
                fit = fit_interior(
                    marks_px=marks,
                    fiducials_mm=cam.fiducials_mm,
                    kind=o.transform,
                    threshold_mm=threshold_mm,
                )
            except PhotogrammetryError as exc:
                raise StageFailed(f"image '{name}': {exc}", stage="interior") from exc
            for mark in fit.rejected:
                ctx.warnings.append(f"image '{name}': fiducial {mark} rejected")
            ctx.warnings.extend(f"image '{name}': {w_}" for w_ in fit.warnings)
            io = InteriorOrientation.from_fit(
                fit,
                principal_point_mm=cam.principal_point_mm,
                distortion=distortion,
                image_size=(w, h),
            )
            entry["fiducials"] = fit.to_dict()
            # In blocks of about 1 mm of film, then enlarged: the mask's edge is a margin
            # (2 mm inside the fiducials' hull, 3 mm about each mark), half a block does not
            # matter, and a 12000 px scan costs 240^2 tests instead of 12000^2.
            block = max(1, round(1.0 / io.mm_per_pixel))
            small = feature_mask(interior=io, fiducials_mm=cam.fiducials_mm, downscale=block)
            mask = cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)
        else:
            assert cam.pixel_size_mm is not None
            io = InteriorOrientation.digital(
                width=w,
                height=h,
                pixel_size_mm=cam.pixel_size_mm,
                principal_point_mm=cam.principal_point_mm,
                distortion=distortion,
            )
            mask = np.full((h, w), 255, np.uint8)
        ok, png = cv2.imencode(".png", mask)
        if not ok:
            raise StageFailed(f"image '{name}': could not encode its mask", stage="interior")
        atomic_write_bytes(mask_dir / f"{name}.png", png.tobytes())
        entry["interior"] = io.to_dict()
        entry["mm_per_px"] = io.mm_per_pixel
        out[name] = entry
        ctx.report_progress((i + 1) / len(inputs.images))
    ctx.save({"images": out})
