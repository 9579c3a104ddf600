"""Calibration protocol model: the API's JSON shape both ways, and named validation errors."""

from __future__ import annotations

import copy
import datetime as dt
import json
import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.photogrammetry.calibration import (
    MEAN_ROW,
    CalibrationError,
    CameraCalibration,
    Decentring,
    DistortionTable,
    RadialCoefficients,
)
from service.photogrammetry.errors import PhotogrammetryError

# The seed's LMK 15 no. 263790 A protocol in the API's JSON shape (API.md "Cameras").
LMK15: dict[str, Any] = {
    "name": "LMK 15 263790 A",
    "kind": "film",
    "focal_mm": 152.135,
    "principal_point_mm": {"x": 0.015, "y": 0.006},
    "fiducials_mm": {
        "1": [110.033, 0.011],
        "2": [-109.968, 0.024],
        "3": [0.030, 110.017],
        "4": [0.043, -109.998],
        "5": [110.036, 109.998],
        "6": [-109.958, -109.981],
        "7": [-109.969, 110.022],
        "8": [110.039, -109.998],
    },
    "fiducial_centre_mm": {"x": 0.036, "y": 0.018},
    "corner_intersection_mm": {"x": 0.039, "y": 0.008},
    "radial_distortion": {
        "radius_mm": [0, 20, 40, 60, 80, 100, 120, 140],
        "distortion_um": {
            "5": [0, 1, 1, -2, -7, -4, 1, 5],
            "6": [0, 1, 1, 2, 0, 2, 5, 1],
            "7": [0, 2, 1, 0, -3, -2, 2, 3],
            "8": [0, 1, 1, 0, -2, -1, 3, 2],
            "průměr": [0, 1, 1, 0, -3, -1, 3, 3],
        },
    },
    "calibration_date": "2003-12-08",
    "serial": "263790 A",
    "lens": "7381668C",
    "camera_type": "LMK 15",
}

DIGITAL: dict[str, Any] = {
    "name": "UltraCam test",
    "kind": "digital",
    "focal_mm": 100.5,
    "principal_point_mm": [0.012, -0.008],
    "pixel_size_um": 4.6,
    "sensor_px": [14430, 9420],
    "radial_distortion": {"k1": -1.5e-6, "k2": 2.0e-10, "k3": 0.0},
    "decentring": {"p1": 1e-7, "p2": -2e-7},
}


def test_lmk15_from_dict_fields() -> None:
    c = CameraCalibration.from_dict(LMK15)
    assert c.kind == "film"
    assert c.focal_mm == 152.135
    assert c.principal_point_mm == (0.015, 0.006)
    assert c.fiducials_mm["6"] == (-109.958, -109.981)
    assert list(c.fiducials_mm) == [str(i) for i in range(1, 9)]
    assert c.fiducial_centre_mm == (0.036, 0.018)
    assert c.corner_intersection_mm == (0.039, 0.008)
    assert c.calibration_date == dt.date(2003, 12, 8)
    table = c.radial_distortion
    assert isinstance(table, DistortionTable)
    assert table.radius_mm == (0.0, 20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0)
    assert list(table.rows_um) == ["5", "6", "7", "8", MEAN_ROW]  # "průměr" -> "mean"
    assert table.rows_um[MEAN_ROW] == (0, 1, 1, 0, -3, -1, 3, 3)
    assert table.diagonal_keys == ("5", "6", "7", "8")
    assert c.format_bounds_mm() == (-109.969, -109.998, 110.039, 110.022)


@pytest.mark.parametrize("data", [LMK15, DIGITAL], ids=["film", "digital"])
def test_dict_round_trip_through_json(data: dict[str, Any]) -> None:
    c = CameraCalibration.from_dict(data)
    d = json.loads(json.dumps(c.to_dict()))
    assert CameraCalibration.from_dict(d) == c
    assert CameraCalibration.from_dict(d).to_dict() == c.to_dict()


def test_mean_only_table_is_a_plain_list() -> None:
    d = copy.deepcopy(LMK15)
    d["radial_distortion"] = {"radius_mm": [0, 20, 40], "distortion_um": [0, 1, 1]}
    c = CameraCalibration.from_dict(d)
    assert c.to_dict()["radial_distortion"] == d["radial_distortion"]
    assert isinstance(c.radial_distortion, DistortionTable)
    assert c.radial_distortion.rows_um == {MEAN_ROW: (0.0, 1.0, 1.0)}


def test_digital_fields_and_format() -> None:
    c = CameraCalibration.from_dict(DIGITAL)
    assert c.radial_distortion == RadialCoefficients(k1=-1.5e-6, k2=2.0e-10, k3=0.0)
    assert c.decentring == Decentring(p1=1e-7, p2=-2e-7)
    assert c.pixel_size_mm == pytest.approx(0.0046)
    hw, hh = 14430 * 0.0046 / 2, 9420 * 0.0046 / 2
    assert c.format_bounds_mm() == pytest.approx((-hw, -hh, hw, hh), rel=1e-15)
    x0, y0 = 0.012, -0.008
    assert c.format_bounds_from_ppa_mm() == pytest.approx(
        (-hw - x0, -hh - y0, hw - x0, hh - y0), rel=1e-15
    )


def test_value_semantics() -> None:
    a = CameraCalibration.from_dict(LMK15)
    b = CameraCalibration.from_dict(copy.deepcopy(LMK15))
    assert a == b
    assert hash(a) == hash(b)
    d = copy.deepcopy(LMK15)
    d["fiducials_mm"]["3"] = [0.031, 110.017]
    assert CameraCalibration.from_dict(d) != a
    with pytest.raises(TypeError):
        a.fiducials_mm["1"] = (0.0, 0.0)  # type: ignore[index]


def _with(path: str, value: Any, base: dict[str, Any] = LMK15) -> dict[str, Any]:
    d = copy.deepcopy(base)
    *parents, last = path.split("/")
    node = d
    for p in parents:
        node = node[p]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return d


_DELETE = object()
_SQUARE4 = {"1": [110, 0], "2": [-110, 0], "3": [0, 110], "4": [0, -110]}

BAD_CASES: list[tuple[str, dict[str, Any], str, str]] = [
    ("f zero", _with("focal_mm", 0.0), "focal_mm", "focal_mm: must be > 0"),
    ("f negative", _with("focal_mm", -152.1), "focal_mm", "must be > 0, got -152.1"),
    ("f nan", _with("focal_mm", math.nan), "focal_mm", "must be finite"),
    ("f text", _with("focal_mm", "abc"), "focal_mm", "must be a number"),
    (
        "3 fiducials",
        _with("fiducials_mm", {"1": [110, 0], "2": [-110, 0], "3": [0, 110]}),
        "fiducials_mm",
        "fiducials_mm: at least 4 needed for a film camera, got 3",
    ),
    (
        "2 fiducials",
        _with("fiducials_mm", {"1": [110, 0], "2": [-110, 0]}),
        "fiducials_mm",
        "at least 4 needed for a film camera, got 2",
    ),
    (
        "duplicate ids (int and str)",
        _with("fiducials_mm", [[1, 110, 0], ["1", -110, 0], [3, 0, 110], [4, 0, -110]]),
        "fiducials_mm",
        "fiducials_mm: ids must be distinct",
    ),
    (
        "collinear",
        _with("fiducials_mm", {"1": [-110, -110], "2": [-30, -30], "3": [40, 40], "4": [110, 110]}),
        "fiducials_mm",
        "fiducials_mm: the marks are collinear",
    ),
    (
        "coincident marks",
        _with("fiducials_mm", {**_SQUARE4, "5": [110, 0]}),
        "fiducials_mm",
        "marks '1' and '5' coincide",
    ),
    (
        "fiducial nan",
        _with("fiducials_mm", {**_SQUARE4, "4": [0, math.nan]}),
        "fiducials_mm['4'].y",
        "must be finite",
    ),
    (
        "radii not increasing",
        _with("radial_distortion", {"radius_mm": [0, 20, 40, 40, 80], "distortion_um": [0] * 5}),
        "radial_distortion.radius_mm",
        "radial_distortion.radius_mm: must be strictly increasing (row 3",
    ),
    (
        "radii decreasing",
        _with("radial_distortion", {"radius_mm": [0, 20, 10], "distortion_um": [0, 1, 1]}),
        "radial_distortion.radius_mm",
        "must be strictly increasing (row 2: 10 after 20)",
    ),
    (
        "length mismatch",
        _with("radial_distortion/distortion_um/5", [0, 1, 1, -2, -7, -4, 1]),
        "radial_distortion",
        "radial_distortion: 8 radii but 7 values in row '5'",
    ),
    (
        "distortion nan",
        _with("radial_distortion/distortion_um/7", [0, 2, 1, 0, math.nan, -2, 2, 3]),
        "radial_distortion.distortion_um['7'][4]",
        "must be finite",
    ),
    (
        "radius inf",
        _with("radial_distortion/radius_mm", [0, 20, 40, 60, 80, 100, 120, math.inf]),
        "radial_distortion.radius_mm[7]",
        "must be finite",
    ),
    (
        "nonzero at radius 0",
        _with("radial_distortion/distortion_um/6", [2, 1, 1, 2, 0, 2, 5, 1]),
        "radial_distortion.distortion_um['6']",
        "must be 0 at radius 0",
    ),
    (
        "row names no fiducial",
        _with("radial_distortion/distortion_um/9", [0] * 8),
        "radial_distortion.distortion_um['9']",
        "row '9' names no fiducial",
    ),
    ("ppa missing", _with("principal_point_mm", _DELETE), "principal_point_mm", "required"),
    ("ppa short", _with("principal_point_mm", [0.1]), "principal_point_mm", "got 1 values"),
    ("kind", _with("kind", "video"), "kind", "must be 'film' or 'digital'"),
    ("unknown field", _with("focal", 152.0), "focal", "unknown field"),
    ("date", _with("calibration_date", "08.12.2003"), "calibration_date", "YYYY-MM-DD"),
    (
        "film with pixel size",
        _with("pixel_size_um", 12.0),
        "pixel_size_um",
        "not used for a film camera",
    ),
    (
        "digital without pixel size",
        _with("pixel_size_um", _DELETE, DIGITAL),
        "pixel_size_um",
        "required for a digital camera",
    ),
    (
        "digital pixel size 0",
        _with("pixel_size_um", 0, DIGITAL),
        "pixel_size_um",
        "must be > 0",
    ),
    (
        "digital sensor fractional",
        _with("sensor_px", [100.5, 80], DIGITAL),
        "sensor_px",
        "width must be a positive integer",
    ),
    (
        "digital with fiducials",
        _with("fiducials_mm", _SQUARE4, DIGITAL),
        "fiducials_mm",
        "only for a film camera",
    ),
    (
        "k nan",
        _with("radial_distortion", {"k1": math.nan}, DIGITAL),
        "radial_distortion.k1",
        "must be finite",
    ),
    (
        "decentring keys",
        _with("decentring", {"p1": 0.0}, DIGITAL),
        "decentring",
        "expected {'p1': .., 'p2': ..}",
    ),
]


@pytest.mark.parametrize(
    ("data", "field", "message"),
    [c[1:] for c in BAD_CASES],
    ids=[c[0] for c in BAD_CASES],
)
def test_bad_protocols_name_the_field(data: dict[str, Any], field: str, message: str) -> None:
    with pytest.raises(CalibrationError) as info:
        CameraCalibration.from_dict(data)
    assert info.value.field == field
    assert message in str(info.value)
    assert str(info.value).startswith(field + ": ")
    assert isinstance(info.value, PhotogrammetryError)
    assert isinstance(info.value, ValueError)


def test_every_bad_case_is_valid_once_repaired() -> None:
    # The table of bad cases differs from a valid protocol in one field only: the base is valid.
    CameraCalibration.from_dict(LMK15)
    CameraCalibration.from_dict(DIGITAL)


def test_collinearity_is_relative_to_the_layout() -> None:
    # A 1 um offset of one mark from the line of 220 mm is not collinear (1 um / 110 mm >> 1e-6).
    fids = {"1": [-110, -110], "2": [-30, -30], "3": [40, 40.001], "4": [110, 110]}
    CameraCalibration.from_dict(_with("fiducials_mm", fids, _with("radial_distortion", _DELETE)))


_finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def film_calibrations(draw: st.DrawFn) -> CameraCalibration:
    base = [(110, 0), (-110, 0), (0, 110), (0, -110), (110, 110), (-110, -110), (-110, 110)]
    n = draw(st.integers(4, 7))
    fids = {str(i + 1): (x + draw(_finite), y + draw(_finite)) for i, (x, y) in enumerate(base[:n])}
    steps = draw(st.lists(st.floats(0.5, 40.0), min_size=2, max_size=9))
    radius = [0.0]
    for s in steps:
        radius.append(radius[-1] + s)
    m = len(radius)
    keys = draw(st.lists(st.sampled_from([*fids, MEAN_ROW]), min_size=1, max_size=4, unique=True))
    rows = {
        k: [0.0] + draw(st.lists(st.floats(-20, 20), min_size=m - 1, max_size=m - 1)) for k in keys
    }
    return CameraCalibration(
        name=draw(st.sampled_from(["RC30 5012", "LMK 15 263790 A", "x"])),
        kind="film",
        focal_mm=draw(st.floats(50, 310)),
        principal_point_mm=(draw(_finite), draw(_finite)),
        fiducials_mm=fids,
        fiducial_centre_mm=draw(st.none() | st.tuples(_finite, _finite)),
        corner_intersection_mm=draw(st.none() | st.tuples(_finite, _finite)),
        radial_distortion=draw(
            st.none() | st.just(DistortionTable(radius_mm=radius, rows_um=rows))
        ),
        calibration_date=draw(st.none() | st.dates()),
        serial=draw(st.none() | st.sampled_from(["263790 A", "5012"])),
        lens=draw(st.none() | st.sampled_from(["7381668C", "UAG-S 13355"])),
        camera_type=draw(st.none() | st.sampled_from(["LMK 15", "RC30"])),
    )


@given(film_calibrations())
def test_random_calibrations_round_trip_through_json(c: CameraCalibration) -> None:
    assert CameraCalibration.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_approximate_fields_round_trip_and_are_checked() -> None:
    data = {
        "name": "EXIF camera",
        "kind": "digital",
        "focal_mm": 8.8,
        "principal_point_mm": [0.0, 0.0],
        "pixel_size_um": 2.4,
        "sensor_px": [4000, 3000],
        "approximate": ["principal_point_mm", "focal_mm", "focal_mm", "radial_distortion"],
    }
    cam = CameraCalibration.from_dict(data)
    assert cam.approximate == ("focal_mm", "principal_point_mm", "radial_distortion")
    assert cam.is_approximate
    assert CameraCalibration.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam
    calibrated = CameraCalibration.from_dict({k: v for k, v in data.items() if k != "approximate"})
    assert not calibrated.is_approximate
    assert "approximate" not in calibrated.to_dict()
    with pytest.raises(CalibrationError, match=r"approximate: unknown field 'f'"):
        CameraCalibration.from_dict({**data, "approximate": ["f"]})
    with pytest.raises(CalibrationError, match="approximate: expected a list"):
        CameraCalibration.from_dict({**data, "approximate": "focal_mm"})
