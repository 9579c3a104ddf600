"""Benchmark: our bundle adjustment against pycolmap's Ceres adjustment on the same problem.

For each block size N (``large_block``: film camera, ~150 tie point observations per image,
track length 3-4, no control; the same start values for both), each solver runs in a fresh
process (so that its peak memory is its own), after a warm-up on a small block (numba's
cached kernels and pycolmap load once per process). Printed per size: wall time, final cost
``v'Pv`` (= 2 x Ceres' cost, see bench/ceres_baseline.py), iterations, peak RSS, the ratio
ours / Ceres, and the time to compute every image's exterior-orientation covariance.

Baselines:
- ``ceres/pycolmap-tol``: pycolmap's solver defaults, which converge to rounding: the same
  final cost as ours (equal to ~1e-12), so this ratio is at equal final cost.
- ``ceres/ceres-tol``: Ceres's own defaults (function tolerance 1e-6), which stop ~5e-7 above
  the minimum; compared with the time our (converging) run first reached a cost at or below
  Ceres's final cost (``ours@ceres-cost``, from our cost history).

Both use SPARSE_SCHUR and 2 threads. The gauge: image 0 fixed and one coordinate of image 1
(ours: its centre; Ceres: its translation; they differ by a scale only).

Run: ``.venv/bin/python bench/bundle.py --images 50 200 1000 --runs 3``.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _worker(kind: str, n_images: int, seed: int) -> dict[str, float]:
    sys.path.insert(0, str(ROOT))
    from bench.ceres_baseline import solve_ceres
    from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
    from service.synthetic.simulate import large_block

    def ours(p, ftol: float, cov: bool):  # type: ignore[no-untyped-def]
        g = int(np.argmax(np.abs(p.position[1] - p.position[0])))
        o = AdjustmentOptions(
            fixed_images=(0,),
            fixed_parameters=((1, g),),
            blunder_detection=False,
            compute_covariance=cov,
            function_tolerance=ftol,
        )
        return adjust(p, o)

    warm = large_block(n_images=12, rng_seed=99).problem
    if kind.startswith("ours"):
        ours(warm, 1e-12, True)
    else:
        solve_ceres(problem=warm, settings="pycolmap")
    p = large_block(n_images=n_images, rng_seed=seed).problem
    out: dict[str, float] = {}
    if kind == "ours":
        t0 = time.perf_counter()
        r = ours(p, 1e-12, False)
        out["time"] = time.perf_counter() - t0
        out["cost"] = r.cost
        out["iterations"] = r.iterations
        # Seconds from the call to the start of the iterations, to place the cost history.
        out["setup"] = out["time"] - r.timings["total"] + r.timings.get("structure", 0.0)
        out["history"] = [list(h) for h in r.cost_history]  # type: ignore[assignment]
        rc = ours(p, 1e-12, True)
        out["covariance"] = rc.timings.get("covariance", np.nan)
    else:
        settings = "pycolmap" if kind == "ceres-pycolmap" else "ceres"
        c = solve_ceres(problem=p, settings=settings, covariance=True)
        out["time"] = c.wall_time_s
        out["cost"] = 2 * c.final_cost
        out["iterations"] = c.iterations
        out["covariance"] = c.covariance_time_s
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _run(kind: str, n: int, seed: int) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--worker", kind, "--images", str(n), "--seed", str(seed)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
    result: dict[str, float] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, nargs="+", default=[50, 200, 1000])
    parser.add_argument("--runs", type=int, default=3, help="runs per solver and size (median)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker, args.images[0], args.seed)))
        return
    kinds = ["ours", "ceres-pycolmap", "ceres-ceres"]
    print(
        f"{'N':>5} {'solver':16s} {'time s':>8s} {'cost':>14s} {'iter':>5s} "
        f"{'cov s':>7s} {'RSS MB':>7s} {'ratio':>6s}"
    )
    for n in args.images:
        med: dict[str, dict[str, float]] = {}
        all_runs: dict[str, list[dict[str, float]]] = {}
        for kind in kinds:
            runs = [_run(kind, n, args.seed) for _ in range(args.runs)]
            all_runs[kind] = runs
            med[kind] = {
                k: statistics.median(float(r[k]) for r in runs) for k in runs[0] if k != "history"
            }
        # Time at which our run first reached Ceres's (own tolerances) final cost.
        target = med["ceres-ceres"]["cost"] * (1 + 1e-12)
        reach = []
        for r in all_runs["ours"]:
            hist = r["history"]  # type: ignore[index]
            first = next(t for t, c in hist if c <= target)  # type: ignore[attr-defined]
            reach.append(first + r["setup"])
        med["ours@ceres-cost"] = {**med["ours"], "time": statistics.median(reach)}
        med["ours@ceres-cost"]["cost"] = next(
            c
            for t, c in all_runs["ours"][0]["history"]
            if c <= target  # type: ignore[attr-defined]
        )
        for kind in ["ours", "ceres-pycolmap", "ours@ceres-cost", "ceres-ceres"]:
            m = med[kind]
            base = {"ours": "ceres-pycolmap", "ours@ceres-cost": "ceres-ceres"}.get(kind)
            ratio = f"{m['time'] / med[base]['time']:6.2f}" if base else ""
            print(
                f"{n:5d} {kind:16s} {m['time']:8.3f} {m['cost']:14.6f} {m['iterations']:5.0f} "
                f"{m['covariance']:7.2f} {m['peak_rss_mb']:7.0f} {ratio:>6s}"
            )
        print(
            f"{'':5s} ratio = ours / ceres at equal final cost: the converged minimum "
            "(pycolmap tolerances), and the cost where Ceres's own tolerances stop"
        )


if __name__ == "__main__":
    main()
