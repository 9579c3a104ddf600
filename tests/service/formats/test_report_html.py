"""The HTML report: content, escaping, embedded PNGs, well-formed markup, empty inputs."""

from __future__ import annotations

import base64
import copy
import re
from html.parser import HTMLParser
from typing import Any

import numpy as np
import pytest

from service.formats.report_html import render_report_html

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EVIL = "<script>alert(1)</script>"

# Elements that have no end tag (HTML5 void elements).
_VOID = {"meta", "img", "br", "hr", "link", "input", "col", "area", "base", "source", "wbr"}


class _StrictChecker(HTMLParser):
    """Every non-void element closed in order, one doctype, text collected."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.doctype = 0
        self.text: list[str] = []
        self.scripts = 0

    def handle_decl(self, decl: str) -> None:
        self.doctype += decl.lower() == "doctype html"

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "script":
            self.scripts += 1
        if tag not in _VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def _check_html(html: str) -> _StrictChecker:
    p = _StrictChecker()
    p.feed(html)
    p.close()
    assert p.errors == []
    assert p.stack == []
    assert p.doctype == 1
    return p


def _sample() -> dict[str, Any]:
    """A 3 x 4 image UTM block with 8 control points (one excluded) and 12 check points."""
    rng = np.random.default_rng(11)
    exterior: list[dict[str, Any]] = []
    for i in range(12):
        r, c = divmod(i, 4)
        exterior.append(
            {
                "image": f"IMG_{i:04d}.tif",
                "X": 460_000.0 + 400.0 * c + rng.normal(0, 2),
                "Y": 5_550_000.0 + 600.0 * r + rng.normal(0, 2),
                "Z": 1_500.0 + rng.normal(0, 1),
                "omega": float(rng.normal(0, 0.3)),
                "phi": float(rng.normal(0, 0.3)),
                "kappa": 90.0 + float(rng.normal(0, 0.5)),
                "sigma": {
                    "X": 0.021 + 0.001 * i,
                    "Y": 0.018,
                    "Z": 0.012,
                    "omega": 0.0011,
                    "phi": 0.0012,
                    "kappa": 0.0004,
                },
            }
        )
    points: list[dict[str, Any]] = []

    def point(name: str, role: str, used: bool, d: tuple[float, float, float] | None) -> None:
        g = {
            "X": float(460_000 + rng.uniform(0, 1200)),
            "Y": float(5_550_000 + rng.uniform(0, 1200)),
            "Z": float(rng.uniform(250, 320)),
        }
        points.append(
            {
                "name": name,
                "role": role,
                "used_as_control": used,
                "given": g,
                "adjusted": None
                if d is None
                else {"X": g["X"] + d[0], "Y": g["Y"] + d[1], "Z": g["Z"] + d[2]},
                "residual": None if d is None else {"dX": d[0], "dY": d[1], "dZ": d[2]},
                "images": 4,
            }
        )

    for k in range(7):
        point(f"GCP{k + 1}", "control", True, (0.01 * (-1) ** k, -0.008, 0.015 * (-1) ** k))
    point("GCP8", "control", False, (0.45, -0.30, 1.2))  # excluded by data snooping
    for k in range(11):
        point(f"CHK{k + 1}", "check", True, (0.012 * (-1) ** k, 0.01, -0.02 * (-1) ** k))
    point("CHK_OUT", "check", True, (0.25, 0.0, 0.01))  # > 3 RMSE in X
    point(EVIL, "check", True, (0.005, 0.004, 0.003))
    point("CHK_NOT_SEEN", "check", True, None)

    def rmse(role: str, key: str) -> float:
        v = [
            p["residual"][key]
            for p in points
            if p["role"] == role and p["residual"] is not None and p["used_as_control"]
        ]
        return float(np.sqrt(np.mean(np.square(v))))

    summary = {
        role: {
            "rmse_X": rmse(role, "dX"),
            "rmse_Y": rmse(role, "dY"),
            "rmse_Z": rmse(role, "dZ"),
            "count": sum(
                1
                for p in points
                if p["role"] == role and p["residual"] is not None and p["used_as_control"]
            ),
        }
        for role in ("control", "check")
    }
    report = {
        "sigma0": 1.0234,
        "image_sigma_um": 3.0,
        "image_sigma_estimated": True,
        "variance_factors": {"tie": 0.9713, "control_measurements": 1.2468},
        "redundancy": 15877,
        "observations": 24_000,
        "unknowns": 8123,
        "iterations": 6,
        "datum": "control",
        "rms_image_residual_um": 3.12,
        "rms_image_residual_px": 0.2345,
        "tie_points": 2700,
        "multiplicity_histogram": {"2": 1200, "3": 900, "4": 400, "5": 150, "6": 50},
        "rejected_observations": [
            {
                "kind": "image",
                "image": "IMG_0003.tif",
                "point": "t1234",
                "normalized_residual": 7.81,
                "residual": [0.0123, -0.0045],
            },
            {
                "kind": "control",
                "image": None,
                "point": "GCP8",
                "normalized_residual": 12.5,
                "residual": [0.45, -0.3, 1.2],
            },
        ],
        "oriented_images": 12,
        "images": 13,
        "summary": summary,
        "interior_orientation": {e["image"]: {"rms_px": 0.41, "rms_mm": 0.0062} for e in exterior},
        "calibration": None,
        "timings": {"ingest": 0.5, "interior": 2.25, "sfm": 61.0, "adjust": 12.75},
        "warnings": ["image IMG_0012.tif was not oriented: 3 tie points", f"point {EVIL} odd"],
    }
    return {
        "project_name": f"Brno 2026 {EVIL}",
        "crs": {"horizontal": "EPSG:25833", "vertical": "ellipsoidal"},
        "angle_unit": "deg",
        "report": report,
        "exterior": exterior,
        "points": points,
    }


def _pngs(html: str) -> list[bytes]:
    return [
        base64.b64decode(m, validate=True)
        for m in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    ]


def _row(html: str, first_cell: str) -> str:
    m = re.search(r"<tr[^>]*>\s*<td>" + re.escape(first_cell) + r"</td>.*?</tr>", html, re.S)
    assert m, first_cell
    return m.group(0)


def test_sample_report_content() -> None:
    s = _sample()
    html = render_report_html(**s)
    parser = _check_html(html)
    text = "".join(parser.text)
    for name in ("GCP1", "GCP8", "CHK_OUT", "CHK_NOT_SEEN", "IMG_0000.tif", "IMG_0011.tif"):
        assert name in text
    summary = s["report"]["summary"]
    for role in ("control", "check"):
        for key in ("rmse_X", "rmse_Y", "rmse_Z"):
            assert f"{summary[role][key]:.4f}" in html
    assert "1.023" in text  # sigma0
    assert "(estimated from the block)" in text
    assert "control measurements 1.247, tie 0.971" in text
    assert "15877" in text
    assert "24000 / 8123" in text
    assert "12 / 13" in text  # oriented images of all
    assert "0.234" in text  # RMS px
    assert "EPSG:25833 (ETRS89 / UTM zone 33N)" in text
    assert "ellipsoidal heights" in text
    # The excluded control point is marked, the outlier flagged in X only.
    assert "excluded" in _row(html, "GCP8")
    out_row = _row(html, "CHK_OUT")
    assert '<td class="n flag">0.2500</td>' in out_row
    assert "3 RMSE: dX" in out_row
    assert "flag" not in _row(html, "CHK1")
    assert "not intersected" in _row(html, "CHK_NOT_SEEN")
    # Warnings come before the summary, and prominently.
    assert html.index("was not oriented") < html.index('id="summary"')
    assert 'class="warnings"' in html
    # Rejected observations, the largest first; image residual in micrometres.
    assert html.index("12.50") < html.index("7.81")
    assert "x 12.3 µm, y -4.5 µm" in text
    assert "total" in text
    assert "76.50" in text  # timings total
    # No external resources.
    assert not re.search(r'(src|href)="(?!data:|#)', html)
    assert parser.scripts == 0


def test_plots_are_embedded_pngs() -> None:
    html = render_report_html(**_sample())
    pngs = _pngs(html)
    assert len(pngs) == 3  # plan view, sigma bars, multiplicity
    for png in pngs:
        assert png.startswith(PNG_SIGNATURE)
        assert len(png) > 5000
    m = re.search(r"Horizontal residual vectors .*? drawn (\d+(?:\.\d+)?) times", html)
    assert m
    factor = float(m.group(1))
    # The scale: the longest regular vector (CHK_OUT, 0.25 m) spans at most 12 % of the block,
    # the excluded GCP8 (0.54 m) at most 40 %; and the factor is the largest such 1-2-5 number.
    xy = np.array([[e["X"], e["Y"]] for e in _sample()["exterior"]])
    extent = float(np.ptp(xy, axis=0).max())
    allowed = min(0.12 * extent / 0.25, 0.40 * extent / np.hypot(0.45, 0.30))
    assert factor <= allowed
    assert factor > allowed / 2.5


def test_user_names_are_escaped() -> None:
    html = render_report_html(**_sample())
    assert EVIL not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert html.count("&lt;script&gt;") >= 4  # title, header, points table, warning
    assert "<script" not in html


def test_deterministic() -> None:
    s = _sample()
    assert render_report_html(**s) == render_report_html(**copy.deepcopy(s))


def test_minimal_report_renders() -> None:
    s = _sample()
    report = s["report"]
    report.update(
        {
            "warnings": [],
            "rejected_observations": [],
            "multiplicity_histogram": {},
            "interior_orientation": {},
            "timings": {},
            "rms_image_residual_um": None,
            "summary": {
                "control": {"rmse_X": None, "rmse_Y": None, "rmse_Z": None, "count": 0},
                "check": {"rmse_X": None, "rmse_Y": None, "rmse_Z": None, "count": 0},
            },
        }
    )
    html = render_report_html(**{**s, "points": []})
    text = "".join(_check_html(html).text)
    assert "Warnings: none." in text
    assert "Points: none." in text
    assert "Rejected observations: none." in text
    assert "Timings: none." in text
    assert "Tie point multiplicity: none." in text
    assert len(_pngs(html)) == 2  # plan view of the image centres, sigma bars
    html = render_report_html(**{**s, "points": [], "exterior": []})
    text = "".join(_check_html(html).text)
    assert "Oriented images: none." in text
    assert "Plan view: none" in text
    assert _pngs(html) == []


def test_no_check_points_and_no_residuals() -> None:
    s = _sample()
    points = [p for p in s["points"] if p["role"] == "control"]
    points[0] = {**points[0], "adjusted": None, "residual": None}
    s["report"]["summary"]["check"] = {"rmse_X": None, "rmse_Y": None, "rmse_Z": None, "count": 0}
    html = render_report_html(**{**s, "points": points})
    text = "".join(_check_html(html).text)
    assert "CHK1" not in text
    check_row = re.search(r"<tr><td>check</td>.*?</tr>", html, re.S)
    assert check_row
    assert check_row.group(0).count(">none<") == 5
    # 7 control points: nothing can exceed 3 RMSE, and the page says why.
    assert "With 7 control points no control residual can exceed 3 RMSE" in text


@pytest.mark.parametrize(("unit", "text"), [("gon", "100.000000"), ("rad", "1.57079633")])
def test_angle_units_and_calibration(unit: str, text: str) -> None:
    s = _sample()
    s["exterior"][0]["kappa"] = 100.0 if unit == "gon" else np.pi / 2
    s["report"]["calibration"] = [[152.1351, 0.0021, -0.0043, 0.0051, -0.0007, 0.0, 1e-5, 0.0]]
    html = render_report_html(**{**s, "angle_unit": unit})
    _check_html(html)
    assert f"kappa [{unit}]" in html
    assert text in _row(html, "IMG_0000.tif")
    assert "152.13510" in html
    assert "Self-calibration: none" not in html


def test_large_block_and_geographic_crs() -> None:
    """100 images (no labels, no per-image ticks) in EPSG:4326; matplotlib must not warn."""
    s = _sample()
    base = s["exterior"][0]
    s["exterior"] = [
        {**base, "image": f"I{i}", "X": 14.40 + 0.001 * (i % 10), "Y": 50.05 + 0.001 * (i // 10)}
        for i in range(100)
    ]
    for p in s["points"]:
        p["given"] = {"X": 14.405, "Y": 50.055, "Z": p["given"]["Z"]}
    html = render_report_html(**{**s, "crs": {"horizontal": "EPSG:4326", "vertical": "EPSG:5773"}})
    _check_html(html)
    assert "RMSE X [deg]" in html
    assert "EPSG:5773 (EGM96 height)" in html
    assert "14.400000000" in html  # 9 decimals of a degree: 0.1 mm
    assert len(_pngs(html)) == 3


def test_calibration_table_with_held_parameter_and_correlations() -> None:
    s = _sample()
    row = {"unit": "mm", "initial": 30.4, "prior": 30.0, "prior_sigma": 0.9, "sigma": 0.0}
    s["report"]["calibration"] = [[30.0, 0.01, 0.0, -0.02, 0.001, 0.0, 0.0, 0.0]]
    s["report"]["calibration_table"] = [
        {
            "camera": "exif <cam>",
            "radius_mm": 14.4,
            "parameters": [
                {**row, "parameter": "f", "estimated": 30.0, "status": "held (not determined)"},
                {
                    **row,
                    "parameter": "K1",
                    "estimated": -0.0215,
                    "sigma": 0.0002,
                    "prior_sigma": None,
                    "status": "estimated",
                },
            ],
            "exterior_correlations": [
                {
                    "parameter": "f",
                    "element": "Z0",
                    "image": None,
                    "images": 24,
                    "correlation": 0.99998,
                },
                {
                    "parameter": "K1",
                    "element": "Z0",
                    "image": "IMG_1",
                    "images": 1,
                    "correlation": 0.3,
                },
            ],
        }
    ]
    html = render_report_html(**s)
    text = " ".join(_check_html(html).text)
    assert "held (not determined)" in text
    assert "30.000000 ± 0.900" in text
    assert "f with the mean Z0 of 24 images: +1.000" in text
    assert "K1 with Z0 of image IMG_1" not in text  # below 0.9
    assert "exif &lt;cam&gt;" in html
