"""Measurement: are the reported exterior orientation sigmas honest, pooled over seeds?

On one block of 6-8 images the RMS of error / reported sigma is a noisy statistic (the errors
of a block share its datum: few effective samples), so this runs the whole pipeline
(:func:`workers.pipeline.run_pipeline`, no REST) on several seeds of each case and reports the
ratio ``sqrt(mean((error / sigma)^2))`` per block and pooled over the seeds (the mean of the
squares over every seed, image and element), per group (position X Y Z, attitude omega phi
kappa) and per element, with sigma0 and the applied variance factors. The goal of issue 10 is
a pooled ratio in 0.7-1.4.

Cases (``aerotri synth`` blocks, :func:`workers.synth.write_block`): ``film`` (2 x 3, 800 px),
``digital`` (2 x 4, 800 px), ``wrong`` (the digital block with one control point 4 m off at a
centimetre sigma). For ``wrong`` each seed is also re-run (features, matches and the SfM model
from a stage cache) with the point as a check point (``without``) and with its given
coordinates corrected by truth/block.json's ``given_minus_true_m`` (``corrected``), and the RMS
of the projection-centre errors of the three is compared (issue 10: wrong within 1.3 times
without).

Run: ``.venv/bin/python bench/honesty.py [--seeds 5 --first-seed 100 --cases film,digital,wrong
--json out.json]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from workers.block import read_block  # noqa: E402
from workers.cache import StageCache  # noqa: E402
from workers.outputs import AdjustOutput  # noqa: E402
from workers.pipeline import run_pipeline  # noqa: E402
from workers.store import StageStore  # noqa: E402
from workers.synth import write_block  # noqa: E402

ELEMENTS = ("X", "Y", "Z", "omega", "phi", "kappa")
GROUPS = {"position": ("X", "Y", "Z"), "attitude": ("omega", "phi", "kappa")}
CASES: dict[str, dict[str, Any]] = {
    "film": {"camera": "film", "strips": 2, "images_per_strip": 3, "scan_px": 800},
    "digital": {"camera": "digital", "strips": 2, "images_per_strip": 4, "scan_px": 800},
    "wrong": {
        "camera": "digital",
        "strips": 2,
        "images_per_strip": 4,
        "scan_px": 800,
        "wrong_control": 1,
        "wrong_control_m": 4.0,
    },
}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def errors(block: Path, exterior: list[dict[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """Per element: error against truth/exterior.csv and the reported sigma, over images
    (angles in the block's unit, degrees for synth blocks)."""
    truth = {r["image"]: r for r in _rows(block / "truth" / "exterior.csv")}
    out: dict[str, dict[str, np.ndarray]] = {}
    for k in ELEMENTS:
        err = np.array([e[k] - float(truth[e["image"]][k]) for e in exterior])
        if k in GROUPS["attitude"]:
            err = (err + 180.0) % 360.0 - 180.0
        out[k] = {"error": err, "sigma": np.array([e["sigma"][k] for e in exterior])}
    return out


def run(block: Path, work: Path, cache: StageCache) -> dict[str, Any]:
    """Run the pipeline; the adjustment's saved output with the run's seconds."""
    t0 = time.perf_counter()
    inputs = read_block(block)
    run_pipeline(inputs, work, cache=cache)
    out = StageStore(work).output(AdjustOutput)
    adj, _ = out.to_json()
    adj["exterior"] = out.exterior_in(inputs.angle_unit)  # the stage keeps radians
    adj["_seconds"] = time.perf_counter() - t0
    return adj


def variant(block: Path, dest: Path, name: str, shift: list[float], role: str) -> Path:
    """A copy of ``block`` whose point ``name`` has its given coordinates minus ``shift``
    (corrected) or, with role ``check``, is a check point (images linked, not copied)."""
    shutil.copytree(block, dest, ignore=shutil.ignore_patterns("images"))
    (dest / "images").symlink_to((block / "images").resolve())
    rows = _rows(block / "points.csv")
    with (block / "points.csv").open(newline="") as fh:
        fields = list(csv.DictReader(fh).fieldnames or [])
    for r in rows:
        if r["name"] == name:
            r["role"] = role
            if role == "control":
                for a, k in enumerate("XYZ"):
                    if r.get(k):
                        r[k] = repr(float(r[k]) - shift[a])
    with (dest / "points.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return dest


def measure(block: Path, adj: dict[str, Any]) -> dict[str, Any]:
    e = errors(block, adj["exterior"])
    comps = {c["group"]: c for c in adj.get("variance_components", [])}
    return {
        "z2": {k: (e[k]["error"] / e[k]["sigma"]) ** 2 for k in ELEMENTS},
        "rms": {
            k: (
                float(np.sqrt(np.mean(e[k]["error"] ** 2))),
                float(np.sqrt(np.mean(e[k]["sigma"] ** 2))),
            )
            for k in ELEMENTS
        },
        "centre_rms_m": float(
            np.sqrt(np.mean(sum(e[k]["error"] ** 2 for k in GROUPS["position"])))
        ),
        "sigma0": adj["sigma0"],
        "factors": {g: c["factor"] for g, c in comps.items() if c["applied"]},
        "seconds": adj["_seconds"],
        "demoted": adj.get("control_turned_into_tie_points", []),
    }


def ratios(z2: dict[str, list[np.ndarray]]) -> dict[str, float]:
    """RMS of error/sigma per element and per group from lists of squared ratios."""
    out = {k: float(np.sqrt(np.mean(np.concatenate(z2[k])))) for k in ELEMENTS}
    for g, ks in GROUPS.items():
        out[g] = float(np.sqrt(np.mean(np.concatenate([np.concatenate(z2[k]) for k in ks]))))
    return out


def fmt(r: dict[str, float]) -> str:
    return f"pos {r['position']:.2f} att {r['attitude']:.2f} | " + " ".join(
        f"{k} {r[k]:.2f}" for k in ELEMENTS
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--cases", default="film,digital,wrong")
    parser.add_argument("--json", type=Path, default=None, help="Write the numbers here.")
    args = parser.parse_args()
    import pycolmap

    pycolmap.logging.minloglevel = 2
    table: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        cache = StageCache(tmp / "cache", max_bytes=4 << 30)
        for case in args.cases.split(","):
            pooled: dict[str, list[np.ndarray]] = {k: [] for k in ELEMENTS}
            per_seed = []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                block = tmp / f"{case}-{seed}"
                write_block(block, seed=seed, **CASES[case])
                truth = json.loads((block / "truth" / "block.json").read_text())
                try:
                    m = measure(block, run(block, tmp / f"w-{case}-{seed}", cache))
                except Exception as exc:  # a failed run is a result too
                    print(f"{case} seed {seed}: FAILED {type(exc).__name__}: {exc}", flush=True)
                    per_seed.append({"seed": seed, "failed": str(exc)})
                    continue
                for k in ELEMENTS:
                    pooled[k].append(m["z2"][k])
                r = ratios({k: [m["z2"][k]] for k in ELEMENTS})
                row: dict[str, Any] = {
                    "seed": seed,
                    "ratio": r,
                    "sigma0": m["sigma0"],
                    "factors": m["factors"],
                    "gsd_m": truth["gsd_m"],
                    "centre_rms_gsd": m["centre_rms_m"] / truth["gsd_m"],
                }
                line = (
                    f"{case} seed {seed}: {fmt(r)} | sigma0 {m['sigma0']:.3f} factors "
                    + " ".join(f"{g[:12]} {f:.2f}" for g, f in m["factors"].items())
                    + f" | centres {row['centre_rms_gsd']:.3f} GSD ({m['seconds']:.0f} s)"
                    + "\n    RMS error (RMS sigma), m and deg: "
                    + ", ".join(f"{k} {a:.3g} ({b:.3g})" for k, (a, b) in m["rms"].items())
                )
                if case == "wrong":
                    (w,) = truth["wrong_control"]
                    row["demoted"] = m["demoted"]
                    row["wrong_named"] = w["name"] in m["demoted"]
                    rms = {"wrong": m["centre_rms_m"]}
                    for name, role in (("without", "check"), ("corrected", "control")):
                        b2 = variant(
                            block, tmp / f"{case}-{seed}-{name}", w["name"],
                            w["given_minus_true_m"], role,
                        )  # fmt: skip
                        m2 = measure(b2, run(b2, tmp / f"w-{case}-{seed}-{name}", cache))
                        rms[name] = m2["centre_rms_m"]
                        row[f"ratio_{name}"] = ratios({k: [m2["z2"][k]] for k in ELEMENTS})
                    row["centres_gsd"] = {k: v / truth["gsd_m"] for k, v in rms.items()}
                    line += (
                        f"\n    {w['name']} demoted {row['wrong_named']}; centres (GSD) "
                        + " ".join(f"{k} {v:.3f}" for k, v in row["centres_gsd"].items())
                        + f"; wrong/without {rms['wrong'] / rms['without']:.2f} "
                        f"wrong/corrected {rms['wrong'] / rms['corrected']:.2f}"
                        f"\n    honesty without: {fmt(row['ratio_without'])}"
                        f"\n    honesty corrected: {fmt(row['ratio_corrected'])}"
                    )
                print(line, flush=True)
                per_seed.append(row)
            ok = [r for r in per_seed if "ratio" in r]
            summary: dict[str, Any] = {"per_seed": per_seed}
            if ok:
                summary["pooled"] = ratios(pooled)
                print(f"{case} POOLED over {len(ok)} seeds: {fmt(summary['pooled'])}")
                print(
                    f"{case} sigma0 mean {np.mean([r['sigma0'] for r in ok]):.3f}; "
                    f"centres RMS mean {np.mean([r['centre_rms_gsd'] for r in ok]):.3f} GSD"
                )
            if case == "wrong" and ok:
                c = {k: np.array([r["centres_gsd"][k] for r in ok]) for k in ok[0]["centres_gsd"]}
                q = {
                    k: float(np.sqrt(np.mean(c["wrong"] ** 2) / np.mean(c[k] ** 2)))
                    for k in ("without", "corrected")
                }
                summary["pooled_centre_ratio"] = q
                print(
                    f"wrong POOLED centres RMS ratio: wrong/without {q['without']:.2f}, "
                    f"wrong/corrected {q['corrected']:.2f}; named "
                    f"{sum(r['wrong_named'] for r in ok)} of {len(ok)}"
                )
            table[case] = summary
            sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps(table, indent=1, default=float))


if __name__ == "__main__":
    main()
