"""The datum rule of the service: does a project have enough control or GNSS to fix the datum?

One rule (service.photogrammetry.control.datum_verdict: at least 3 control points that fix a
7-parameter datum, i.e. heights at one or more, plan coordinates at 2 or more, not all on one
line in plan; else GNSS positions of 3 images), asked in three places with what each knows:

- at the job's submission (service.repository.create_job): the control points measured in
  an image, the images with GNSS positions;
- at ingest (workers.stages.ingest): the same from the block folder;
- in the absolute stage (workers.stages.absolute): the control points intersected in the
  oriented images, the oriented images with GNSS positions; there the datum is then also
  judged from the fit (service.photogrammetry.control.assess_datum).

Height-only control points (components 'z') fix no plan parameter: three of them alone are
refused in all three places (the adjustment would refuse them too: they fix 3 of the 7
datum parameters).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from service.photogrammetry.control import (
    MIN_CONTROL_POINTS,
    MIN_GNSS_POSITIONS,
    DatumVerdict,
    datum_verdict,
)

__all__ = [
    "ControlPointLike",
    "DatumVerdict",
    "control_coordinates",
    "datum_of",
    "datum_refusal",
]


class ControlPointLike(Protocol):
    """A control point as the block folder (PointRecord) and the database (Point) hold it."""

    @property
    def X(self) -> float | None: ...
    @property
    def Y(self) -> float | None: ...
    @property
    def Z(self) -> float | None: ...
    @property
    def components(self) -> str: ...
    @property
    def sigma_xy_m(self) -> float | None: ...
    @property
    def sigma_z_m(self) -> float | None: ...


def control_coordinates(control: Sequence[ControlPointLike]) -> tuple[np.ndarray, np.ndarray]:
    """The given coordinates ``(n, 3)`` of control points (NaN for a coordinate not held)
    and their standard deviations ``(n, 3)``: ``inf`` for a component not given (components
    'xy': no height; 'z': no plan position, its X, Y only approximate), NaN for one given
    without a stated sigma."""
    xyz = np.array(
        [[np.nan if v is None else v for v in (p.X, p.Y, p.Z)] for p in control], dtype=float
    ).reshape(-1, 3)
    sig = np.array(
        [
            [np.nan if p.sigma_xy_m is None else p.sigma_xy_m] * 2
            + [np.nan if p.sigma_z_m is None else p.sigma_z_m]
            for p in control
        ],
        dtype=float,
    ).reshape(-1, 3)
    given = np.array(
        [["x" in p.components] * 2 + ["z" in p.components] for p in control], dtype=bool
    ).reshape(-1, 3)
    return xyz, np.where(given, sig, np.inf)


def datum_of(control: Sequence[ControlPointLike], n_gnss: int) -> DatumVerdict:
    """The datum rule for these control points and ``n_gnss`` GNSS positions of images.

    The rule needs only which components are given, not their sigmas; a height point's X, Y
    (its approximate position) count for the spread of the control in plan."""
    xyz, sig = control_coordinates(control)
    given = np.isfinite(sig) | np.isnan(sig)
    return datum_verdict(target=xyz, target_sigma=np.where(given, 1.0, np.inf), n_gnss=n_gnss)


def datum_refusal(verdict: DatumVerdict, counted: str, where: str = "") -> str:
    """The reason for a verdict without a datum source, e.g. "3 measured control point(s)
    and 0 GNSS position(s): ...", with ``counted`` saying which points were counted and
    ``where`` (e.g. " in the oriented images") where."""
    return (
        f"{verdict.n_control} {counted} control point(s) and {verdict.n_gnss} GNSS "
        f"position(s){where}: {verdict.control_defect}; the datum needs at least "
        f"{MIN_CONTROL_POINTS} "
        f"control points that fix it, or GNSS positions of {MIN_GNSS_POSITIONS} images"
    )
