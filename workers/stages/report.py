"""Stage 8, report: the statistics and the exports (exterior orientation CSV and OPK, point
residuals CSV, the JSON report)."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

import numpy as np

from service.formats.exports import exterior_opk

from ..context import StageContext
from ..outputs import AdjustOutput, InteriorOutput, ReportOutput
from ..store import atomic_write_text


def _rmse(values: list[dict[str, float]], key: str) -> float | None:
    v = [r[key] for r in values if r.get(key) is not None]
    return float(np.sqrt(np.mean(np.square(v)))) if v else None


def summary(points: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for role in ("control", "check"):
        res = [
            p["residual"]
            for p in points
            if p["role"] == role
            and p["residual"] is not None
            and (role == "check" or p["used_as_control"])
        ]
        out[role] = {
            "rmse_X": _rmse(res, "dX"),
            "rmse_Y": _rmse(res, "dY"),
            "rmse_Z": _rmse(res, "dZ"),
            "count": len(res),
        }
    return out


def exterior_csv(exterior: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = ["X", "Y", "Z", "omega", "phi", "kappa"]
    w.writerow(["image", *cols, *[f"sigma_{c}" for c in cols]])
    for e in exterior:
        w.writerow([e["image"], *[repr(e[c]) for c in cols], *[repr(e["sigma"][c]) for c in cols]])
    return buf.getvalue()


def points_csv(points: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        [
            "name",
            "role",
            "used_as_control",
            "X",
            "Y",
            "Z",
            "adj_X",
            "adj_Y",
            "adj_Z",
            "dX",
            "dY",
            "dZ",
            "images",
        ]
    )
    for p in points:
        a, r, g = p["adjusted"], p["residual"], p["given"]
        w.writerow(
            [
                p["name"],
                p["role"],
                p["used_as_control"],
                g["X"],
                g["Y"],
                g["Z"],
                *(["", "", ""] if a is None else [a["X"], a["Y"], a["Z"]]),
                *(["", "", ""] if r is None else [r["dX"], r["dY"], r["dZ"]]),
                p["images"],
            ]
        )
    return buf.getvalue()


def report(ctx: StageContext) -> None:
    adj = ctx.output(AdjustOutput)
    warnings: list[str] = []
    timings: dict[str, float] = {}
    for stage in ("ingest", "interior", "features", "matching", "sfm", "absolute", "adjust"):
        meta, _ = ctx.load(stage)
        warnings.extend(meta.get("_warnings", []))
        timings[stage] = float(meta.get("_seconds", 0.0))
    interior = ctx.output(InteriorOutput).images
    rep = {
        "sigma0": adj.sigma0,
        "image_sigma_um": adj.image_sigma_um,
        "redundancy": adj.redundancy,
        "observations": adj.observations,
        "unknowns": adj.unknowns,
        "iterations": adj.iterations,
        "datum": adj.datum,
        "rms_image_residual_um": adj.rms_image_residual_um,
        "rms_image_residual_px": adj.rms_image_residual_px,
        "tie_points": adj.tie_points,
        "multiplicity_histogram": adj.multiplicity_histogram,
        "rejected_observations": adj.rejected_observations,
        "oriented_images": len(adj.exterior),
        "images": len(ctx.inputs.images),
        "summary": summary(adj.points),
        "interior_orientation": {
            n: {
                "rms_px": e.get("fiducials", {}).get("rms_px"),
                "rms_mm": e.get("fiducials", {}).get("rms_mm"),
            }
            for n, e in interior.items()
        },
        "calibration": adj.calibration,
        "calibration_cameras": adj.calibration_cameras,
        "calibration_table": adj.calibration_table or [],
        "image_sigma_estimated": adj.image_sigma_estimated,
        "variance_factors": adj.variance_factors,
        "variance_components": adj.variance_components,
        "control_point_tests": adj.control_point_tests,
        "timings": timings,
        "warnings": warnings,
    }
    out = ctx.paths.results
    exterior = adj.exterior_in(ctx.inputs.angle_unit)
    atomic_write_text(out / "exterior.csv", exterior_csv(exterior))
    atomic_write_text(
        out / "exterior.opk",
        exterior_opk(exterior=exterior, angle_unit=ctx.inputs.angle_unit),
    )
    atomic_write_text(out / "points.csv", points_csv(adj.points))
    atomic_write_text(out / "report.json", json.dumps(rep, indent=1))
    ctx.save_output(ReportOutput(rep))
