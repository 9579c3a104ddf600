"""Synthetic film scans with known truth for the fiducial and interior orientation tests.

The scans are rendered through a known scan transform (rotation, film shrinkage, offset; see
service.synthetic.scan): the true pixel position of every mark is
``pixel_from_film @ (x, y, 1)``, independent of the detector. Windows are rendered on demand
(SyntheticScanReader), so a 20 um scan of 12500 x 12500 px costs only what the detector reads.
JPEG is OpenCV's encoder and decoder applied to 8-aligned windows, which for a grey baseline
JPEG (8 x 8 blocks coded independently) gives the same pixels as compressing the whole scan
(checked in test_fiducials.py).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from service.photogrammetry.fiducials import (
    FiducialDetection,
    FiducialMark,
)
from service.synthetic.scan import (
    SyntheticScanReader,
    scan_geometry,
)

# The seed's LMK 15 no. 263790 A protocol: fiducials and PPA (tests/data).
from tests.lmk15 import LMK

DOT = FiducialMark(kind="dot", diameter_mm=1.2)


class JpegReader:
    """A JPEG-compressed view of a reader: each window is widened to the 8 x 8 block grid,
    encoded and decoded with OpenCV (grey, baseline), and cropped."""

    def __init__(self, reader: Any, quality: int = 90) -> None:
        self.reader = reader
        self.shape = reader.shape
        self.quality = quality

    def read(self, row0: int, row1: int, col0: int, col1: int) -> np.ndarray:
        r0, c0 = row0 // 8 * 8, col0 // 8 * 8
        r1 = min(self.shape[0], -(-row1 // 8) * 8)
        c1 = min(self.shape[1], -(-col1 // 8) * 8)
        win = self.reader.read(r0, r1, c0, c1)
        ok, buf = cv2.imencode(".jpg", win, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        assert ok
        dec = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        return dec[row0 - r0 : row1 - r0, col0 - c0 : col1 - c0]


def make_scan(
    pixel_mm: float,
    *,
    mark: FiducialMark = DOT,
    polarity: str = "dark",
    seed: int = 0,
    rotation_deg: float = 0.3,
    scale: tuple[float, float] = (0.9995, 0.9990),
    offset_mm: tuple[float, float] = (1.3, -0.8),
    scan_rotation_deg: float = 0.0,
    extent_mm: float = 250.0,
    **render: Any,
) -> tuple[SyntheticScanReader, np.ndarray]:
    """A windowed synthetic scan of the LMK layout and its ``pixel_from_film``."""
    n = round(extent_mm / pixel_mm)
    shape = (n, n)
    P = scan_geometry(
        shape=shape,
        pixel_size_mm=pixel_mm,
        rotation_deg=rotation_deg,
        scale=scale,
        offset_mm=offset_mm,
        scan_rotation_deg=scan_rotation_deg,
    )
    opts = {"noise_dn": 3.0, "seed": seed, **render}
    reader = SyntheticScanReader(
        shape,
        {"pixel_from_film": P, "fiducials_mm": LMK, "mark": mark, "polarity": polarity, **opts},
    )
    return reader, P


def truth_px(P: np.ndarray, names: Any = LMK) -> dict[str, np.ndarray]:
    out = {}
    for k in names:
        h = P @ np.array([*LMK[k], 1.0])
        out[k] = h[:2] / h[2]
    return out


def errors_px(det: FiducialDetection, P: np.ndarray) -> np.ndarray:
    t = truth_px(P)
    return np.array([np.subtract(det[k], t[k]) for k in det])
