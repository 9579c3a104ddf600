"""The HTML report's variance components and control point tests (service.formats.report_html)."""

from __future__ import annotations

from html.parser import HTMLParser

from service.formats.report_html import render_report_html


class _Cells(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.cells: list[str] = []
        self._in = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self._in = tag in ("td", "th")
        if self._in:
            self.cells.append("")

    def handle_endtag(self, tag: str) -> None:
        self._in = False

    def handle_data(self, data: str) -> None:
        if self._in:
            self.cells[-1] += data


def _report(**extra: object) -> dict[str, object]:
    return {"sigma0": 1.0, "summary": {}, "warnings": [], **extra}


def test_groups_and_control_tests_are_listed() -> None:
    rows = [
        {
            "group": "tie_measurements",
            "unit": "px",
            "apriori_sigma": 0.5,
            "sigma": 0.1066,
            "factor": 0.2132,
            "observations": 19876,
            "redundancy_share": 0.9978,
            "applied": True,
            "note": "estimated and applied",
        },
        {
            "group": "control_coordinates",
            "unit": "m",
            "apriori_sigma": 0.02,
            "sigma": None,
            "factor": None,
            "observations": 18,
            "redundancy_share": 0.0,
            "applied": False,
            "note": "too little redundancy (0.0 < 10): a priori sigma kept",
        },
    ]
    tests = [
        {
            "point": "C02",
            "testable": True,
            "difference_m": {"X": 6.426, "Y": 0.672, "Z": 0.772},
            "sigma_difference_m": {"X": 1.129, "Y": 1.371, "Z": 2.554},
            "statistic": 54.8,
            "critical_value": 20.0,
            "components": 3,
            "failed": True,
        },
        {
            "point": "C05",
            "testable": True,
            "difference_m": {"X": 4.1, "Y": 0.01, "Z": -0.02},
            "sigma_difference_m": {"X": 0.05, "Y": 0.05, "Z": 0.09},
            "statistic": 6700.0,
            "critical_value": 20.0,
            "components": 3,
            "failed": True,
            "components_left_out": "X",
        },
    ]
    html = render_report_html(
        project_name="p",
        crs={"horizontal": "EPSG:25833", "vertical": "ellipsoidal"},
        angle_unit="deg",
        report=_report(variance_components=rows, control_point_tests=tests),
        exterior=[],
        points=[],
    )
    parser = _Cells()
    parser.feed(html)
    cells = parser.cells
    i = cells.index("tie measurements")
    assert cells[i : i + 8] == [
        "tie measurements",
        "19876",
        "0.500 px",
        "0.107 px",
        "0.213",
        "99.8 %",
        "yes",
        "estimated and applied",
    ]
    j = cells.index("control coordinates")
    assert cells[j + 3] == "none"
    assert cells[j + 6] == "no"
    k = cells.index("C02")
    assert cells[k + 1] == "X 6.426, Y 0.672, Z 0.772"
    assert cells[k + 5] == "fails: used as a tie point"
    k = cells.index("C05")
    assert cells[k + 5] == "fails: its X left out, the rest kept"
    empty = render_report_html(
        project_name="p",
        crs={"horizontal": "EPSG:25833", "vertical": "ellipsoidal"},
        angle_unit="deg",
        report=_report(),
        exterior=[],
        points=[],
    )
    assert "Variance components: none." in empty
    assert "Control points tested" not in empty
