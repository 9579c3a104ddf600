"""Camera calibration protocols: one typed, validated model for film and digital cameras.

The model follows the camera body of the API (API.md, "Cameras") and the interior orientation
of CONVENTIONS.md ("Interior orientation"): the camera constant ``f``, the principal point of
autocollimation PPA ``(x0, y0)`` in the image frame, for a film camera the calibrated fiducial
coordinates with the fiducial centre FC and the intersection of the corner-fiducial lines FCC,
for a digital camera the pixel size and the sensor size, and the radial distortion either as a
protocol table (dr in um at radius r in mm, one row per semi-diagonal keyed by the fiducial it
points to, plus their mean, as in the seed's LMK 15 no. 263790 A protocol) or as the
coefficients ``k1, k2, k3`` of ``dr = k1 r^3 + k2 r^5 + k3 r^7`` (r and dr in mm), with optional
decentring ``p1, p2`` (1/mm; see :mod:`.distortion` for the formula and its sign).

Everything here is a frozen value: tuples of floats and read-only mappings, so that two
calibrations compare equal exactly when all their numbers are equal (a protocol written out and
read back compares equal to the original). Every validation failure raises
:class:`CalibrationError` whose ``field`` names the offending field in the API's JSON shape
(``"focal_mm"``, ``"fiducials_mm"``, ``"radial_distortion.radius_mm"``, ...).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from .errors import PhotogrammetryError

__all__ = [
    "APPROXIMATE_FIELDS",
    "MEAN_ROW",
    "CalibrationError",
    "CameraCalibration",
    "CameraKind",
    "Decentring",
    "DistortionTable",
    "RadialCoefficients",
]

CameraKind = Literal["film", "digital"]

#: Key of the mean row of a distortion table ("průměr" in the seed's protocol).
MEAN_ROW = "mean"
_MEAN_ALIASES = frozenset({"mean", "průměr", "prumer", "average", "avg", "ø"})


class CalibrationError(PhotogrammetryError):
    """A calibration protocol is invalid; ``field`` names the field at fault.

    The message is ``"<field>: <what is wrong>"`` so that it can be shown to a user as is.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}")


# ----------------------------------------------------------------------------- value checks


def _number(fld: str, value: Any) -> float:
    if isinstance(value, bool) or value is None:
        raise CalibrationError(fld, f"must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(fld, f"must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise CalibrationError(fld, f"must be finite, got {v}")
    return v


def _point(fld: str, value: Any) -> tuple[float, float]:
    if isinstance(value, Mapping):
        if set(value) != {"x", "y"}:
            raise CalibrationError(fld, f"expected {{'x': .., 'y': ..}}, got keys {sorted(value)}")
        return (_number(f"{fld}.x", value["x"]), _number(f"{fld}.y", value["y"]))
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise CalibrationError(fld, f"expected a point (x, y), got {value!r}")
    items = list(value)
    if len(items) != 2:
        raise CalibrationError(fld, f"expected a point (x, y), got {len(items)} values")
    return (_number(f"{fld}.x", items[0]), _number(f"{fld}.y", items[1]))


def _vector(fld: str, value: Any) -> tuple[float, ...]:
    if isinstance(value, str | bytes | Mapping) or not isinstance(value, Iterable):
        raise CalibrationError(fld, f"expected a list of numbers, got {value!r}")
    return tuple(_number(f"{fld}[{i}]", v) for i, v in enumerate(value))


def _text(fld: str, value: Any) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise CalibrationError(fld, f"must be text, got {value!r}")
    value = " ".join(value.split())  # one space between words: the text layout needs it
    return value or None


def _fiducial_id(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise CalibrationError("fiducials_mm", f"ids must be text or integers, got {value!r}")
    s = " ".join(str(value).split())
    if not s:
        raise CalibrationError("fiducials_mm", "ids must not be empty")
    return s


def _row_key(value: Any) -> str:
    s = str(value).strip()
    return MEAN_ROW if s.casefold() in _MEAN_ALIASES else s


# ----------------------------------------------------------------------------- parts


@dataclass(frozen=True)
class DistortionTable:
    """A radial distortion table of a calibration protocol (CONVENTIONS.md).

    Attributes
    ----------
    radius_mm : tuple of float
        Radii r (mm) from the PPA, >= 0 and strictly increasing.
    rows_um : mapping str -> tuple of float
        Distortion dr (um) at each radius, one row per semi-diagonal keyed by the id of the
        fiducial it points to (``"5"`` ... ``"8"`` in the seed), and/or the mean row keyed
        :data:`MEAN_ROW` (``"mean"``; the seed's "průměr"). Row order is kept as given.
        dr > 0: the measured point lies further out than the ideal one.
    """

    radius_mm: tuple[float, ...]
    rows_um: Mapping[str, tuple[float, ...]] = field(hash=False)

    def __post_init__(self) -> None:
        radius = _vector("radial_distortion.radius_mm", self.radius_mm)
        if len(radius) < 2:
            raise CalibrationError(
                "radial_distortion.radius_mm", f"at least 2 radii needed, got {len(radius)}"
            )
        if radius[0] < 0:
            raise CalibrationError("radial_distortion.radius_mm", f"must be >= 0, got {radius[0]}")
        for i in range(1, len(radius)):
            if not radius[i] > radius[i - 1]:
                raise CalibrationError(
                    "radial_distortion.radius_mm",
                    f"must be strictly increasing (row {i}: {radius[i]:g} after {radius[i - 1]:g})",
                )
        if not isinstance(self.rows_um, Mapping):
            raise CalibrationError(
                "radial_distortion.distortion_um", "expected a mapping of rows {key: [values]}"
            )
        if not self.rows_um:
            raise CalibrationError("radial_distortion.distortion_um", "no distortion row given")
        rows: dict[str, tuple[float, ...]] = {}
        for key, values in self.rows_um.items():
            k = _row_key(key)
            if not k:
                raise CalibrationError("radial_distortion.distortion_um", "empty row key")
            if k in rows:
                raise CalibrationError("radial_distortion.distortion_um", f"row {k!r} given twice")
            vals = _vector(f"radial_distortion.distortion_um[{k!r}]", values)
            if len(vals) != len(radius):
                raise CalibrationError(
                    "radial_distortion",
                    f"{len(radius)} radii but {len(vals)} values in row {k!r}",
                )
            if radius[0] == 0.0 and vals[0] != 0.0:
                raise CalibrationError(
                    f"radial_distortion.distortion_um[{k!r}]",
                    f"must be 0 at radius 0, got {vals[0]:g}",
                )
            rows[k] = vals
        object.__setattr__(self, "radius_mm", radius)
        object.__setattr__(self, "rows_um", MappingProxyType(rows))

    @property
    def has_mean(self) -> bool:
        """True when the table holds the mean row."""
        return MEAN_ROW in self.rows_um

    @property
    def diagonal_keys(self) -> tuple[str, ...]:
        """Keys of the per-semi-diagonal rows (every row but the mean), in table order."""
        return tuple(k for k in self.rows_um if k != MEAN_ROW)

    def to_dict(self) -> dict[str, Any]:
        """The API's JSON shape: ``distortion_um`` a list when the table is only a mean row."""
        if tuple(self.rows_um) == (MEAN_ROW,):
            values: Any = list(self.rows_um[MEAN_ROW])
        else:
            values = {k: list(v) for k, v in self.rows_um.items()}
        return {"radius_mm": list(self.radius_mm), "distortion_um": values}


@dataclass(frozen=True)
class RadialCoefficients:
    """Radial distortion ``dr = k1 r^3 + k2 r^5 + k3 r^7`` with r and dr in mm (API.md).

    Equivalently ``x_measured = x_ideal (1 + k1 r^2 + k2 r^4 + k3 r^6)`` at the ideal radius
    (see :class:`.distortion.BrownDistortion`).
    """

    k1: float
    k2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3"):
            object.__setattr__(
                self, name, _number(f"radial_distortion.{name}", getattr(self, name))
            )

    def to_dict(self) -> dict[str, Any]:
        """The API's JSON shape ``{"k1", "k2", "k3"}``."""
        return {"k1": self.k1, "k2": self.k2, "k3": self.k3}


@dataclass(frozen=True)
class Decentring:
    """Decentring distortion ``p1, p2`` (1/mm), Fryer & Brown (1986) term order.

    ``dx = p1 (r^2 + 2 x^2) + 2 p2 x y``, ``dy = 2 p1 x y + p2 (r^2 + 2 y^2)`` in the image frame
    (y up), relative to the PPA, evaluated at the ideal point (see :mod:`.distortion`).
    """

    p1: float
    p2: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p1", _number("decentring.p1", self.p1))
        object.__setattr__(self, "p2", _number("decentring.p2", self.p2))

    def to_dict(self) -> dict[str, Any]:
        """The API's JSON shape ``{"p1", "p2"}``."""
        return {"p1": self.p1, "p2": self.p2}


# ----------------------------------------------------------------------------- the protocol


_DICT_FIELDS = frozenset(
    {
        "name",
        "kind",
        "focal_mm",
        "principal_point_mm",
        "fiducials_mm",
        "fiducial_centre_mm",
        "corner_intersection_mm",
        "pixel_size_um",
        "sensor_px",
        "radial_distortion",
        "decentring",
        "calibration_date",
        "serial",
        "lens",
        "camera_type",
        "approximate",
    }
)


def _fiducials(value: Any) -> dict[str, tuple[float, float]]:
    """Fiducials from a mapping {id: (x, y)} or a list of (id, x, y) triples."""
    pairs: list[tuple[Any, Any]]
    if isinstance(value, Mapping):
        pairs = list(value.items())
    elif isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise CalibrationError(
            "fiducials_mm", f"expected {{id: [x, y]}} or [[id, x, y], ...], got {value!r}"
        )
    else:
        pairs = []
        for i, item in enumerate(value):
            if isinstance(item, str | bytes) or not isinstance(item, Iterable):
                raise CalibrationError("fiducials_mm", f"item {i}: expected [id, x, y]")
            parts = list(item)
            if len(parts) != 3:
                raise CalibrationError("fiducials_mm", f"item {i}: expected [id, x, y]")
            pairs.append((parts[0], parts[1:]))
    out: dict[str, tuple[float, float]] = {}
    for key, xy in pairs:
        fid = _fiducial_id(key)
        if fid in out:
            raise CalibrationError("fiducials_mm", f"ids must be distinct ({fid!r} given twice)")
        out[fid] = _point(f"fiducials_mm[{fid!r}]", xy)
    return out


def _check_fiducial_layout(fids: Mapping[str, tuple[float, float]]) -> None:
    if len(fids) < 4:
        raise CalibrationError(
            "fiducials_mm", f"at least 4 needed for a film camera, got {len(fids)}"
        )
    ids = list(fids)
    xy = np.array([fids[k] for k in ids], dtype=np.float64)
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    scale = float(d.max())
    if scale == 0.0:
        raise CalibrationError("fiducials_mm", "all marks coincide")
    close = np.argwhere(np.triu(d <= 1e-9 * scale, k=1))
    if close.size:
        i, j = (int(v) for v in close[0])
        raise CalibrationError("fiducials_mm", f"marks {ids[i]!r} and {ids[j]!r} coincide")
    centred = xy - xy.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    # The spread across the best-fitting line, relative to the spread along it: below 1e-6
    # (0.1 um across for marks 100 mm apart) no affine transform is determined.
    if s[1] <= 1e-6 * s[0]:
        raise CalibrationError(
            "fiducials_mm", f"the marks are collinear (spread across their line {s[1]:.3g} mm)"
        )


@dataclass(frozen=True)
class CameraCalibration:
    """A camera's calibration protocol, film or digital (API.md "Cameras", CONVENTIONS.md).

    Attributes
    ----------
    name : str
        Display name, e.g. ``"LMK 15 263790 A"``.
    kind : {"film", "digital"}
    focal_mm : float
        Camera constant f (mm), > 0.
    principal_point_mm : (float, float)
        PPA (x0, y0) in the image frame (mm): from the fiducial centre FC for film, from the
        sensor centre for digital (CONVENTIONS.md "Coordinate systems").
    fiducials_mm : mapping id -> (x, y)
        Calibrated fiducial coordinates (mm), film only (>= 4, distinct ids, not collinear);
        empty for digital.
    fiducial_centre_mm, corner_intersection_mm : (float, float) or None
        FC and FCC of the protocol (film only, optional).
    pixel_size_um : float or None
        Digital only (required there): pixel pitch (um), > 0.
    sensor_px : (int, int) or None
        Digital only (required there): sensor width and height (px).
    radial_distortion : DistortionTable, RadialCoefficients or None
        None means no radial distortion. Table row keys other than ``"mean"`` must be ids of
        fiducials (their direction defines the semi-diagonal).
    decentring : Decentring or None
    calibration_date : datetime.date or None
    serial, lens, camera_type : str or None
        Camera serial ("Číslo kamery"), lens serial ("Číslo objektivu"), camera type
        ("Typ kamery", e.g. ``"LMK 15"``).
    approximate : tuple of str
        The fields known only approximately (a camera without a protocol, e.g. from EXIF):
        any of :data:`APPROXIMATE_FIELDS`, sorted. Empty for a calibrated camera. The pipeline
        refines these (COLMAP's intrinsics in the SfM, self-calibration in the adjustment, the
        given values entering as weighted priors) instead of holding them fixed.
    """

    name: str
    kind: CameraKind
    focal_mm: float
    principal_point_mm: tuple[float, float]
    fiducials_mm: Mapping[str, tuple[float, float]] = field(
        default_factory=lambda: MappingProxyType({}), hash=False
    )
    fiducial_centre_mm: tuple[float, float] | None = None
    corner_intersection_mm: tuple[float, float] | None = None
    pixel_size_um: float | None = None
    sensor_px: tuple[int, int] | None = None
    radial_distortion: DistortionTable | RadialCoefficients | None = None
    decentring: Decentring | None = None
    calibration_date: _dt.date | None = None
    serial: str | None = None
    lens: str | None = None
    camera_type: str | None = None
    approximate: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        setv = object.__setattr__
        setv(self, "approximate", _approximate(self.approximate))
        name = _text("name", self.name)
        if name is None:
            raise CalibrationError("name", "must not be empty")
        setv(self, "name", name)
        if self.kind not in ("film", "digital"):
            raise CalibrationError("kind", f"must be 'film' or 'digital', got {self.kind!r}")
        f = _number("focal_mm", self.focal_mm)
        if f <= 0:
            raise CalibrationError("focal_mm", f"must be > 0, got {f:g}")
        setv(self, "focal_mm", f)
        setv(self, "principal_point_mm", _point("principal_point_mm", self.principal_point_mm))
        fids = _fiducials(self.fiducials_mm)
        setv(self, "fiducials_mm", MappingProxyType(fids))
        for name_ in ("fiducial_centre_mm", "corner_intersection_mm"):
            v = getattr(self, name_)
            setv(self, name_, None if v is None else _point(name_, v))
        if self.kind == "film":
            _check_fiducial_layout(fids)
            for name_ in ("pixel_size_um", "sensor_px"):
                if getattr(self, name_) is not None:
                    raise CalibrationError(
                        name_, "not used for a film camera (a scan's pixel size is per image)"
                    )
        else:
            for name_ in ("fiducials_mm", "fiducial_centre_mm", "corner_intersection_mm"):
                if getattr(self, name_):
                    raise CalibrationError(name_, "only for a film camera")
            if self.pixel_size_um is None:
                raise CalibrationError("pixel_size_um", "required for a digital camera")
            px = _number("pixel_size_um", self.pixel_size_um)
            if px <= 0:
                raise CalibrationError("pixel_size_um", f"must be > 0, got {px:g}")
            setv(self, "pixel_size_um", px)
            setv(self, "sensor_px", self._sensor(self.sensor_px))
        rd = self.radial_distortion
        if rd is not None and not isinstance(rd, DistortionTable | RadialCoefficients):
            raise CalibrationError(
                "radial_distortion", "expected a DistortionTable or RadialCoefficients"
            )
        if isinstance(rd, DistortionTable):
            for key in rd.diagonal_keys:
                if key not in fids:
                    raise CalibrationError(
                        f"radial_distortion.distortion_um[{key!r}]",
                        f"row {key!r} names no fiducial (rows are 'mean' or a fiducial id "
                        "giving the semi-diagonal's direction)",
                    )
        if self.decentring is not None and not isinstance(self.decentring, Decentring):
            raise CalibrationError("decentring", "expected a Decentring")
        d = self.calibration_date
        if d is not None and (not isinstance(d, _dt.date) or isinstance(d, _dt.datetime)):
            raise CalibrationError("calibration_date", f"expected a date, got {d!r}")
        for name_ in ("serial", "lens", "camera_type"):
            setv(self, name_, _text(name_, getattr(self, name_)))

    @staticmethod
    def _sensor(value: Any) -> tuple[int, int]:
        if value is None:
            raise CalibrationError("sensor_px", "required for a digital camera")
        if isinstance(value, str | bytes) or not isinstance(value, Iterable):
            raise CalibrationError("sensor_px", f"expected [width, height], got {value!r}")
        items = list(value)
        if len(items) != 2:
            raise CalibrationError("sensor_px", f"expected [width, height], got {len(items)}")
        out = []
        for label, v in zip(("width", "height"), items, strict=True):
            n = _number(f"sensor_px.{label}", v)
            if n != int(n) or n < 1:
                raise CalibrationError("sensor_px", f"{label} must be a positive integer, got {v}")
            out.append(int(n))
        return (out[0], out[1])

    # ------------------------------------------------------------------------- derived

    @property
    def pixel_size_mm(self) -> float | None:
        """Pixel pitch (mm) of a digital camera, None for film."""
        return None if self.pixel_size_um is None else self.pixel_size_um / 1000.0

    def format_bounds_mm(self) -> tuple[float, float, float, float]:
        """The image format ``(xmin, ymin, xmax, ymax)`` in the image frame (mm).

        Film: the bounding box of the calibrated fiducials (the marks sit at the edges and
        corners of the format). Digital: the sensor, centred on the origin
        (``x' = (col - w/2) * pixel_size``, CONVENTIONS.md).
        """
        if self.kind == "film":
            xy = np.array(list(self.fiducials_mm.values()), dtype=np.float64)
            lo, hi = xy.min(axis=0), xy.max(axis=0)
            return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        assert self.sensor_px is not None
        assert self.pixel_size_um is not None
        hw = self.sensor_px[0] * self.pixel_size_um / 2000.0
        hh = self.sensor_px[1] * self.pixel_size_um / 2000.0
        return (-hw, -hh, hw, hh)

    def format_bounds_from_ppa_mm(self) -> tuple[float, float, float, float]:
        """:meth:`format_bounds_mm` shifted to coordinates relative to the PPA."""
        x0, y0 = self.principal_point_mm
        a, b, c, d = self.format_bounds_mm()
        return (a - x0, b - y0, c - x0, d - y0)

    # ------------------------------------------------------------------------- dict I/O

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CameraCalibration:
        """Build from the API's JSON shape (API.md "Cameras"); unknown keys are refused.

        ``principal_point_mm`` etc. are ``{"x", "y"}`` or ``[x, y]``; ``fiducials_mm`` is
        ``{id: [x, y]}`` or ``[[id, x, y], ...]``; ``radial_distortion`` is
        ``{"radius_mm": [...], "distortion_um": [...] or {row: [...]}}`` (a plain list is the
        mean row) or ``{"k1", "k2", "k3"}``; ``decentring`` is ``{"p1", "p2"}``;
        ``calibration_date`` is ISO ``"YYYY-MM-DD"``.
        """
        if not isinstance(data, Mapping):
            raise CalibrationError("protocol", f"expected a JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - _DICT_FIELDS)
        if unknown:
            raise CalibrationError(unknown[0], "unknown field")
        for required in ("name", "kind", "focal_mm", "principal_point_mm"):
            if required not in data:
                raise CalibrationError(required, "required")
        kind = data["kind"]
        return cls(
            name=data["name"],
            kind=kind,
            focal_mm=data["focal_mm"],
            principal_point_mm=_point("principal_point_mm", data["principal_point_mm"]),
            fiducials_mm=_fiducials(data.get("fiducials_mm") or {}),
            fiducial_centre_mm=data.get("fiducial_centre_mm"),
            corner_intersection_mm=data.get("corner_intersection_mm"),
            pixel_size_um=data.get("pixel_size_um"),
            sensor_px=data.get("sensor_px"),
            radial_distortion=_radial_from_dict(data.get("radial_distortion")),
            decentring=_decentring_from_dict(data.get("decentring")),
            calibration_date=_date_from_dict(data.get("calibration_date")),
            serial=data.get("serial"),
            lens=data.get("lens"),
            camera_type=data.get("camera_type"),
            approximate=_approximate(data.get("approximate") or ()),
        )

    def to_dict(self) -> dict[str, Any]:
        """The API's JSON shape; ``from_dict(c.to_dict()) == c``. None fields are left out."""
        out: dict[str, Any] = {
            "name": self.name,
            "kind": self.kind,
            "focal_mm": self.focal_mm,
            "principal_point_mm": {
                "x": self.principal_point_mm[0],
                "y": self.principal_point_mm[1],
            },
        }
        if self.fiducials_mm:
            out["fiducials_mm"] = {k: [v[0], v[1]] for k, v in self.fiducials_mm.items()}
        for name_ in ("fiducial_centre_mm", "corner_intersection_mm"):
            v = getattr(self, name_)
            if v is not None:
                out[name_] = {"x": v[0], "y": v[1]}
        if self.pixel_size_um is not None:
            out["pixel_size_um"] = self.pixel_size_um
        if self.sensor_px is not None:
            out["sensor_px"] = [self.sensor_px[0], self.sensor_px[1]]
        if self.radial_distortion is not None:
            out["radial_distortion"] = self.radial_distortion.to_dict()
        if self.decentring is not None:
            out["decentring"] = self.decentring.to_dict()
        if self.calibration_date is not None:
            out["calibration_date"] = self.calibration_date.isoformat()
        for name_ in ("serial", "lens", "camera_type"):
            v = getattr(self, name_)
            if v is not None:
                out[name_] = v
        if self.approximate:
            out["approximate"] = list(self.approximate)
        return out

    @property
    def is_approximate(self) -> bool:
        """Whether any field is known only approximately (:attr:`approximate`)."""
        return bool(self.approximate)


#: Fields that :attr:`CameraCalibration.approximate` may name.
APPROXIMATE_FIELDS = (
    "focal_mm",
    "principal_point_mm",
    "pixel_size_um",
    "radial_distortion",
    "decentring",
)


def _approximate(value: Any) -> tuple[str, ...]:
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise CalibrationError("approximate", f"expected a list of field names, got {value!r}")
    names = list(value)
    for v in names:
        if v not in APPROXIMATE_FIELDS:
            raise CalibrationError(
                "approximate", f"unknown field {v!r} (one of {', '.join(APPROXIMATE_FIELDS)})"
            )
    return tuple(sorted(set(names)))


def _radial_from_dict(value: Any) -> DistortionTable | RadialCoefficients | None:
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise CalibrationError("radial_distortion", f"expected an object, got {value!r}")
    keys = set(value)
    if keys == {"radius_mm", "distortion_um"}:
        rows = value["distortion_um"]
        if isinstance(rows, Mapping):
            return DistortionTable(radius_mm=value["radius_mm"], rows_um=rows)
        return DistortionTable(radius_mm=value["radius_mm"], rows_um={MEAN_ROW: rows})
    if keys and keys <= {"k1", "k2", "k3"}:
        if "k1" not in keys:
            raise CalibrationError("radial_distortion.k1", "required")
        return RadialCoefficients(**{k: value[k] for k in keys})
    raise CalibrationError(
        "radial_distortion",
        f"expected {{'radius_mm', 'distortion_um'}} or {{'k1', 'k2', 'k3'}}, got keys "
        f"{sorted(keys)}",
    )


def _decentring_from_dict(value: Any) -> Decentring | None:
    if value is None:
        return None
    if not isinstance(value, Mapping) or set(value) != {"p1", "p2"}:
        raise CalibrationError("decentring", f"expected {{'p1': .., 'p2': ..}}, got {value!r}")
    return Decentring(p1=value["p1"], p2=value["p2"])


def _date_from_dict(value: Any) -> _dt.date | None:
    if value is None or (isinstance(value, _dt.date) and not isinstance(value, _dt.datetime)):
        return value
    if not isinstance(value, str):
        raise CalibrationError("calibration_date", f"expected 'YYYY-MM-DD', got {value!r}")
    try:
        return _dt.date.fromisoformat(value.strip())
    except ValueError:
        raise CalibrationError(
            "calibration_date", f"expected 'YYYY-MM-DD', got {value!r}"
        ) from None
