"""OpenDroneMap's ``gcp_list.txt``: a CRS line, then ``geo_x geo_y geo_z im_x im_y image_name
[gcp_name ...]`` per measurement (https://docs.opendronemap.org/gcp/).

Pixel coordinates there follow OpenSfM and OpenCV: the centre of the top-left pixel is (0, 0).
This project's convention (CONVENTIONS.md, PITFALLS.md) puts it at (0.5, 0.5), so the reader
adds 0.5 to both. A measurement without a GCP name is named by its ground coordinates, so the
measurements of one unnamed point still come together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .tables import TableError

SOURCE = "gcp_list.txt"


@dataclass(frozen=True)
class GcpMeasurement:
    point: str
    X: float
    Y: float
    Z: float
    image: str
    col: float  # this project's convention (ODM's value + 0.5)
    row: float
    line: int


@dataclass(frozen=True)
class GcpList:
    crs: str
    measurements: tuple[GcpMeasurement, ...]


def read_gcp_list(*, text: str) -> GcpList:
    """Parse the file; :class:`TableError` naming the line for anything it cannot read."""
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is None:
        raise TableError(SOURCE, 1, None, "empty file: the first line must name the CRS")
    crs = lines[first].strip()
    out: list[GcpMeasurement] = []
    for i in range(first + 1, len(lines)):
        line_no = i + 1
        raw = lines[i].split("#", 1)[0].strip()
        if not raw:
            continue
        parts = raw.split()
        if len(parts) < 6:
            raise TableError(
                SOURCE,
                line_no,
                None,
                "expected geo_x geo_y geo_z im_x im_y "
                f"image_name [gcp_name], got {len(parts)} field(s)",
            )
        names = ("geo_x", "geo_y", "geo_z", "im_x", "im_y")
        vals = []
        for name, tok in zip(names, parts[:5], strict=True):
            try:
                v = float(tok)
            except ValueError:
                raise TableError(SOURCE, line_no, name, f"not a number: {tok!r}") from None
            if not math.isfinite(v):
                raise TableError(SOURCE, line_no, name, f"not finite: {tok!r}")
            vals.append(v)
        image = parts[5]
        point = parts[6] if len(parts) > 6 else f"gcp {vals[0]:.3f} {vals[1]:.3f} {vals[2]:.3f}"
        out.append(
            GcpMeasurement(
                point, vals[0], vals[1], vals[2], image, vals[3] + 0.5, vals[4] + 0.5, line_no
            )
        )
    if not out:
        raise TableError(SOURCE, len(lines), None, "no measurements after the CRS line")
    return GcpList(crs, tuple(out))
