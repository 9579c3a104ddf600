"""Benchmark: a re-run after a control edit (served from the stage cache) against the first run.

The block is rendered once by ``aerotri synth`` (film, LMK 15 scans). Each round runs the
whole pipeline on it with a new, empty stage cache (the baseline: the first run of a block),
then moves every control point's height by 5 cm, changes its sigma and the adjustment's
iteration limit, and runs again on a new work folder with the same cache (ours: only ingest,
absolute, adjust and report run; interior, features, matching and sfm are restored and
verified).
Printed: time per stage of both, the medians over the rounds, and the ratio re-run / first run
(goal < 5 %), plus the size of the cache.

Run: ``.venv/bin/python bench/rerun.py [--runs 3 --reruns 1 --strips 3 --images-per-strip 5
--scan-px 1500 --max-features 8192]`` (``--reruns``: re-runs after each first run, each
with another control edit).
"""

from __future__ import annotations

import argparse
import csv
import io
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.options import AdjustmentJobOptions, JobOptions, MatchingJobOptions  # noqa: E402
from workers.block import read_block  # noqa: E402
from workers.cache import CACHED_STAGES, StageCache  # noqa: E402
from workers.pipeline import PipelineResult, run_pipeline  # noqa: E402
from workers.synth import write_block  # noqa: E402


def edit_control(block: Path, out: Path, dz: float) -> None:
    """A copy of the block (images hard-linked) with every control height moved by ``dz``."""
    shutil.copytree(block, out, copy_function=lambda s, d: shutil.copy2(s, d))
    rows = list(csv.DictReader(io.StringIO((block / "points.csv").read_text())))
    for r in rows:
        if r["role"] == "control":
            r["Z"] = repr(float(r["Z"]) + dz)
            if "sigma_z_m" in r:
                r["sigma_z_m"] = "0.05"
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    (out / "points.csv").write_text(buf.getvalue())


def timed(fn: object, *args: object, **kw: object) -> tuple[PipelineResult, float]:
    t0 = time.perf_counter()
    result = fn(*args, **kw)  # type: ignore[operator]
    return result, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--reruns", type=int, default=1)
    parser.add_argument("--strips", type=int, default=3)
    parser.add_argument("--images-per-strip", type=int, default=5)
    parser.add_argument("--scan-px", type=int, default=1500)
    parser.add_argument("--max-features", type=int, default=8192)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import pycolmap  # only to quieten its log; workers/colmap/ does the work

    pycolmap.logging.minloglevel = 2
    options = JobOptions(matching=MatchingJobOptions(max_features=args.max_features))
    # An adjustment option changes too (a robust loss did not converge on these blocks:
    # "bundle adjustment: no convergence in 100 iterations" with huber, not a cache matter).
    edited_options = JobOptions(
        matching=options.matching, adjustment=AdjustmentJobOptions(max_iterations=150)
    )
    firsts: list[float] = []
    reruns: list[float] = []
    first_stages: list[dict[str, float]] = []
    rerun_stages: list[dict[str, float]] = []
    cache_bytes = 0
    with tempfile.TemporaryDirectory() as tmp:
        block = Path(tmp) / "block"
        write_block(
            block,
            seed=args.seed,
            strips=args.strips,
            images_per_strip=args.images_per_strip,
            camera="film",
            scan_px=args.scan_px,
        )
        edits = []
        for k in range(args.reruns):
            edits.append(Path(tmp) / f"edited{k}")
            edit_control(block, edits[-1], dz=0.05 * (k + 1))
        n_images = len(read_block(block).images)
        for r in range(args.runs):
            cache = StageCache(Path(tmp) / f"cache{r}", max_bytes=50 * 1024**3)
            first, t_first = timed(
                run_pipeline, read_block(block), Path(tmp) / f"first{r}", options, cache=cache
            )
            assert first.cached == (), first.cached
            print(f"round {r + 1}: first run {t_first:7.2f} s", flush=True)
            firsts.append(t_first)
            first_stages.append(first.timings)
            for k, edited in enumerate(edits):
                # read_block is part of the re-run's time: it is what a new job does.
                work = Path(tmp) / f"again{r}_{k}"
                t0 = time.perf_counter()
                again = run_pipeline(read_block(edited), work, edited_options, cache=cache)
                t_again = time.perf_counter() - t0
                assert again.cached == CACHED_STAGES, again.cached
                reruns.append(t_again)
                rerun_stages.append(again.timings)
                print(
                    f"round {r + 1}: first {t_first:7.2f} s, re-run {k + 1} {t_again:6.2f} s "
                    f"({100 * t_again / t_first:.1f} %)",
                    flush=True,
                )
                shutil.rmtree(work)
            cache_bytes = cache.size()
            shutil.rmtree(Path(tmp) / f"first{r}")
            shutil.rmtree(Path(tmp) / f"cache{r}")
    print(
        f"block: {n_images} film scans of {args.scan_px} px, max {args.max_features} features, "
        f"{args.runs} first runs, {len(reruns)} re-runs (medians); cache {cache_bytes / 1e6:.1f} MB"
    )
    print(f"  {'stage':10s} {'first':>8s} {'re-run':>8s}")
    for name in first_stages[0]:
        a = statistics.median(s[name] for s in first_stages)
        b = statistics.median(s[name] for s in rerun_stages)
        src = "cache" if name in CACHED_STAGES else "ran"
        print(f"  {name:10s} {a:8.2f} {b:8.2f}  ({src})")
    f, g = statistics.median(firsts), statistics.median(reruns)
    print(f"first run (whole pipeline)         {f:8.2f} s")
    print(f"re-run after a control edit        {g:8.2f} s")
    print(f"ratio re-run / first run           {100 * g / f:8.2f} %  (goal < 5 %)")


if __name__ == "__main__":
    main()
