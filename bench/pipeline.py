"""Benchmark: the whole pipeline against bare pycolmap on the same block, in one run.

The block is rendered once by ``aerotri synth`` (film, LMK 15 scans). The baseline is bare
pycolmap with the same options: ``extract_features`` (SIFT at full resolution, the same
maximum number of features, masks off), ``match_exhaustive`` and ``incremental_mapping`` with
the camera held fixed (a PINHOLE camera per image at the nominal scan pixel). Ours is
``run_pipeline`` end to end: ingest, interior orientation from the fiducials, the same
pycolmap steps through workers/colmap/ (keypoints mapped through each scan's interior
orientation), absolute orientation, the bundle adjustment with data snooping and all
covariances, and the report. Printed: time per stage, the medians of several runs, and the
overhead ratio ours / baseline (goal <= 1.15).

Run: ``.venv/bin/python bench/pipeline.py [--runs 3 --strips 2 --images-per-strip 4
--scan-px 1000 --max-features 4000]``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import pycolmap

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.options import JobOptions, MatchingJobOptions  # noqa: E402
from workers.block import read_block  # noqa: E402
from workers.pipeline import run_pipeline  # noqa: E402
from workers.synth import write_block  # noqa: E402


def bare_pycolmap(block: Path, work: Path, max_features: int, size: int) -> dict[str, float]:
    """Seconds for extract, exhaustive match and incremental mapping, camera fixed."""
    db = work / "database.db"
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = size
    extraction.sift.max_num_features = max_features
    pycolmap.extract_features(
        db,
        block / "images",
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    times["extract"] = time.perf_counter() - t0
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    times["match"] = time.perf_counter() - t0 - times["extract"]
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.structure_less_registration_fallback = False
    (work / "sparse").mkdir()
    pycolmap.incremental_mapping(db, block / "images", work / "sparse", opts)
    times["map"] = time.perf_counter() - t0 - times["extract"] - times["match"]
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--strips", type=int, default=2)
    parser.add_argument("--images-per-strip", type=int, default=4)
    parser.add_argument("--scan-px", type=int, default=1000)
    parser.add_argument("--max-features", type=int, default=4000)
    args = parser.parse_args()
    pycolmap.logging.minloglevel = 2
    with tempfile.TemporaryDirectory() as tmp:
        block = Path(tmp) / "block"
        write_block(
            block,
            seed=0,
            strips=args.strips,
            images_per_strip=args.images_per_strip,
            scan_px=args.scan_px,
        )
        inputs = read_block(block)
        options = JobOptions(matching=MatchingJobOptions(max_features=args.max_features))
        ours: list[float] = []
        stages: list[dict[str, float]] = []
        bare: list[dict[str, float]] = []
        for r in range(args.runs):
            work = Path(tmp) / f"ours{r}"
            t0 = time.perf_counter()
            result = run_pipeline(inputs, work, options)
            ours.append(time.perf_counter() - t0)
            stages.append(result.timings)
            bw = Path(tmp) / f"bare{r}"
            bw.mkdir()
            bare.append(bare_pycolmap(block, bw, args.max_features, args.scan_px))
            shutil.rmtree(work)
            shutil.rmtree(bw)
    print(
        f"block: {len(inputs.images)} film scans of {args.scan_px} px, "
        f"max {args.max_features} features, {args.runs} runs (medians)"
    )
    for name in stages[0]:
        print(f"  {name:10s} {statistics.median(s[name] for s in stages):8.2f} s")
    for name in bare[0]:
        print(f"  bare {name:7s} {statistics.median(s[name] for s in bare):8.2f} s")
    pairs = (("features", "extract"), ("matching", "match"), ("sfm", "map"))
    for ours_stage, bare_step in pairs:
        d = statistics.median(
            s[ours_stage] - b[bare_step] for s, b in zip(stages, bare, strict=True)
        )
        print(f"  {ours_stage} - bare {bare_step}: {d:+.2f} s")
    extra = [n for n in stages[0] if n not in {p[0] for p in pairs}]
    fixed = statistics.median(sum(s[n] for n in extra) for s in stages)
    print(f"  ours' own stages ({', '.join(extra)}): {fixed:.2f} s")
    o, b = statistics.median(ours), statistics.median(sum(x.values()) for x in bare)
    print(f"ours (whole pipeline)            {o:8.2f} s")
    print(f"bare pycolmap (extract+match+map) {b:8.2f} s")
    print(f"ratio ours / bare pycolmap        {o / b:8.2f}  (goal <= 1.15)")


if __name__ == "__main__":
    main()
