"""Stage 2, interior: per image, pixel -> ideal image mm, and the feature mask.

Film: the fiducial marks are detected (or taken from fiducials.csv), the 2D transform fitted
with named rejections (service.photogrammetry.interior.fit_interior); digital: the pixel size.
The distortion model is the protocol's (service.photogrammetry.distortion). Saved per image:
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


def interior_orientations(ctx: StageContext) -> dict[str, InteriorOrientation]:
    """The saved interior orientation of every image (for later stages): one read of the
    stage's output and one distortion model for them all."""
    meta, _ = ctx.load("interior")
    distortion = distortion_of(ctx.inputs.camera, ctx)
    return {
        name: InteriorOrientation.from_dict(e["interior"], distortion=distortion)
        for name, e in meta["images"].items()
    }


def interior(ctx: StageContext) -> None:
    inputs = ctx.inputs
    cam = inputs.camera
    sizes = ctx.load("ingest")[0]["sizes"]
    distortion = distortion_of(cam, ctx)
    o = ctx.options.interior
    out: dict[str, Any] = {}
    mask_dir = ctx.workdir / "masks"
    mask_dir.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(inputs.images):
        ctx.check_cancel()
        w, h = sizes[name]
        entry: dict[str, Any] = {"width": w, "height": h}
        if cam.kind == "film":
            marks = inputs.fiducials.get(name)
            if marks is None:
                img = cv2.imread(str(inputs.image_dir / name), cv2.IMREAD_GRAYSCALE)
                detection = detect_fiducials(
                    as_window_reader(img),
                    fiducials_mm=cam.fiducials_mm,
                    scan_rotation_deg=o.scan_rotation_deg,
                )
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
            # At a quarter of the resolution, then enlarged: the mask's edge is a margin,
            # a pixel or two does not matter, and it costs a sixteenth.
            small = feature_mask(interior=io, fiducials_mm=cam.fiducials_mm, downscale=4)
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
