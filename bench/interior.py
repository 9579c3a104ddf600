"""Benchmark: fiducial detection on a 15000 x 15000 scan against decoding the scan once.

A synthetic 8-bit scan of the LMK 15 layout (seed, 8 marks at about +-110 mm; scan rotation
0.3 deg, film shrinkage 0.9995 / 0.9990, offset) is rendered band by band into a ``.npy`` file
(never held whole in memory) and written once more as a TIFF with OpenCV (its default LZW
compression, and uncompressed). Each measurement runs in a fresh subprocess so that its peak
resident memory (``ru_maxrss``) is its own:

- baseline: ``cv2.imread`` of the TIFF, the whole image decoded once;
- ours: ``detect_fiducials`` on a ``numpy.memmap`` of the ``.npy`` (through
  ``ArrayWindowReader``), which reads only the windows where the marks must lie, with the pixel
  size given and with it estimated from the image.

Printed: the median wall time of each (``--runs``), detection time as a ratio to the decode
time (goal <= 0.5), and peak memory as a ratio to the decoded image size (goal < 1.5). Both
files sit in the page cache (just written), so the decode baseline is CPU-bound, as is ours.

Run: ``.venv/bin/python bench/interior.py [--size 15000] [--runs 3]``.

``--marks`` instead measures detection without a template (the scale-adaptive search) across
mark kinds, sizes (0.5-4 mm), scan resolutions (10-120 um) and both polarities, on a reduced
format (four marks at about +-18 mm, so that 10 um scans stay small; the search windows do not
depend on the format): a table of marks found and RMS error against the rendered truth (px),
and the CPU time of each detection. ``--old`` adds the detector's former default (1 mm dot,
cross and ring-dot templates) for comparison.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _lmk() -> dict[str, tuple[float, float]]:
    """The seed's LMK 15 fiducials (mm), from its protocol (service/formats/data)."""
    from service.formats.protocol_text import lmk15_protocol_text, read_protocol_text

    cal = read_protocol_text(text=lmk15_protocol_text())
    return {k: (float(v[0]), float(v[1])) for k, v in cal.fiducials_mm.items()}


EXTENT_MM = 250.0


def _peak_rss_bytes() -> int:
    """Peak resident memory of this process image: ``VmHWM`` of /proc/self/status (Linux).

    ``ru_maxrss`` is not used: it keeps the high-water mark of the parent from before
    ``exec`` (the parent holds the scan while writing the TIFFs).
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def build(folder: Path, size: int) -> tuple[Path, Path, Path, float, np.ndarray]:
    """Render the scan into ``scan.npy`` by bands; write ``scan_lzw.tif`` and ``scan_raw.tif``."""
    import cv2

    from service.photogrammetry.fiducials import FiducialMark
    from service.synthetic.scan import render_film_scan, scan_geometry

    pixel = EXTENT_MM / size
    shape = (size, size)
    P = scan_geometry(
        shape=shape,
        pixel_size_mm=pixel,
        rotation_deg=0.3,
        scale=(0.9995, 0.999),
        offset_mm=(1.3, -0.8),
    )
    npy = folder / "scan.npy"
    out = np.lib.format.open_memmap(npy, mode="w+", dtype=np.uint8, shape=shape)
    mark = FiducialMark(kind="dot", diameter_mm=1.2)
    band = 1000
    for r0 in range(0, size, band):
        r1 = min(size, r0 + band)
        out[r0:r1] = render_film_scan(
            shape=shape,
            pixel_from_film=P,
            fiducials_mm=_lmk(),
            mark=mark,
            polarity="dark",
            window=(r0, r1, 0, size),
            noise_dn=3.0,
            seed=1,
        )
    out.flush()
    del out
    img = np.load(npy, mmap_mode="r")
    lzw, raw = folder / "scan_lzw.tif", folder / "scan_raw.tif"
    cv2.imwrite(str(lzw), np.ascontiguousarray(img))  # OpenCV's default: LZW
    cv2.imwrite(str(raw), np.ascontiguousarray(img), [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    return npy, lzw, raw, pixel, P


def child(mode: str, path: str, runs: int, pixel: float | None) -> None:
    """One measurement in this (fresh) process; prints JSON."""
    if mode == "decode":
        import cv2
    else:
        from service.photogrammetry.fiducials import (
            ArrayWindowReader,
            FiducialMark,
            detect_fiducials,
        )

    base = _peak_rss_bytes()
    times = []
    result: dict[str, object] = {}
    for _ in range(runs):
        if mode == "decode":
            t0 = time.perf_counter()
            img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
            times.append(time.perf_counter() - t0)
            result["shape"] = list(img.shape)
            del img
        else:
            mm = np.load(path, mmap_mode="r")
            t0 = time.perf_counter()
            det = detect_fiducials(
                ArrayWindowReader(mm),
                fiducials_mm=_lmk(),
                pixel_size_mm=pixel,
                mark=FiducialMark(kind="dot", diameter_mm=1.2),
            )
            times.append(time.perf_counter() - t0)
            result["marks"] = {k: list(v) for k, v in det.items()}
            result["pixels_read"] = det.pixels_read
            result["pixel_size_mm"] = det.pixel_size_mm
            del mm
    result.update(times=times, base_rss=base, peak_rss=_peak_rss_bytes())
    print(json.dumps(result))


def _run(mode: str, path: Path, runs: int, pixel: float | None) -> dict[str, object]:
    cmd = [sys.executable, __file__, "--child", mode, "--path", str(path), "--runs", str(runs)]
    if pixel is not None:
        cmd += ["--pixel", repr(pixel)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    res: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return res


SMALL = {"1": (18.02, 17.97), "2": (-17.96, 18.03), "3": (-18.01, -17.98), "4": (17.99, -18.04)}
KINDS = ("dot", "cross", "ring_dot", "ring", "cross_ring", "square")


def _run_marks(
    reader: object, P: np.ndarray, given: float | None, priors: dict[str, float], **kw: object
) -> tuple[int, float, float, float]:
    """Marks found, RMS and largest error (px) against the truth, CPU seconds."""
    from service.photogrammetry.fiducials import detect_fiducials

    t0 = time.process_time()
    det = detect_fiducials(reader, fiducials_mm=SMALL, pixel_size_mm=given, **priors, **kw)  # type: ignore[arg-type]
    cpu = time.process_time() - t0
    err = np.array([np.subtract(det[k], (P @ [*SMALL[k], 1.0])[:2]) for k in det]).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(err**2))) if len(det) else float("nan")
    mx = float(np.max(np.hypot(err[:, 0], err[:, 1]))) if len(det) else float("nan")
    return len(det), rms, mx, cpu


def marks_table(sizes: list[float], resolutions: list[int], old: bool) -> None:
    """Print the kind x size x resolution table of the template-free detection."""
    from service.photogrammetry.fiducials import FiducialMark
    from service.synthetic.scan import SyntheticScanReader, scan_geometry

    priors = {"max_offset_mm": 1.0, "max_rotation_deg": 1.0, "max_border_mm": 8.0}
    print(
        f"{'kind':10s} {'mm':>4s} {'um':>4s} {'polarity':8s} {'found':>5s} {'rms px':>7s} "
        f"{'max px':>7s} {'cpu s':>6s}" + ("  old default: found, rms px" if old else "")
    )
    worst = 0.0
    missed = 0
    for i, (kind, size, um) in enumerate(
        (k, d, u) for k in KINDS for d in sizes for u in resolutions
    ):
        polarity = "dark" if i % 2 == 0 else "bright"
        p = um / 1000
        n = round(48.0 / p)
        rng = np.random.default_rng(i)
        P = scan_geometry(
            shape=(n, n),
            pixel_size_mm=p,
            rotation_deg=float(rng.uniform(-0.8, 0.8)),
            scale=(0.9996, 0.9991),
            offset_mm=(float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.8, 0.8))),
        )
        mark = FiducialMark(kind=kind, diameter_mm=size)  # type: ignore[arg-type]
        reader = SyntheticScanReader(
            (n, n),
            {
                "pixel_from_film": P,
                "fiducials_mm": SMALL,
                "mark": mark,
                "polarity": polarity,
                "noise_dn": 3.0,
                "seed": i,
                "format_half_mm": 20.0,
            },
        )
        given = p if um < 60 else None

        found, rms, mx, cpu = _run_marks(reader, P, given, priors)
        missed += len(SMALL) - found
        if found:
            worst = max(worst, rms)
        line = (
            f"{kind:10s} {size:4.1f} {um:4d} {polarity:8s} {found:3d}/{len(SMALL)} {rms:7.3f} "
            f"{mx:7.3f} {cpu:6.2f}"
        )
        if old:
            legacy = [FiducialMark(kind=k) for k in ("dot", "cross", "ring_dot")]  # type: ignore[misc]
            f0, r0, _, _ = _run_marks(reader, P, given, priors, mark=legacy)
            line += f"  {f0:d}/{len(SMALL)} {r0:7.3f}"
        print(line, flush=True)
    print(f"marks missed: {missed}; worst RMS of a scan: {worst:.3f} px (goal <= 0.3)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=15000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--child", choices=["decode", "detect"])
    ap.add_argument("--path")
    ap.add_argument("--pixel", type=float)
    ap.add_argument("--marks", action="store_true", help="the mark kind/size/resolution table")
    ap.add_argument("--old", action="store_true", help="with --marks: also the old default")
    ap.add_argument("--mark-sizes", default="0.5,1,2,4")
    ap.add_argument("--resolutions", default="10,20,40,80,120")
    args = ap.parse_args()
    if args.marks:
        marks_table(
            [float(v) for v in args.mark_sizes.split(",")],
            [int(v) for v in args.resolutions.split(",")],
            args.old,
        )
        return
    if args.child:
        child(args.child, args.path, args.runs, args.pixel)
        return
    with tempfile.TemporaryDirectory(prefix="aerotri-bench-") as tmp:
        t0 = time.perf_counter()
        npy, lzw, raw, pixel, P = build(Path(tmp), args.size)
        decoded = args.size * args.size
        print(
            f"scan {args.size} x {args.size} px uint8 ({decoded / 1e6:.0f} MB decoded), "
            f"{pixel * 1000:.2f} um/px, built in {time.perf_counter() - t0:.1f} s; "
            f"TIFF LZW {lzw.stat().st_size / 1e6:.0f} MB, raw {raw.stat().st_size / 1e6:.0f} MB"
        )
        truth = {k: (P @ [*v, 1.0])[:2] for k, v in _lmk().items()}
        base = {
            name: _run("decode", path, args.runs, None)
            for name, path in (("cv2.imread TIFF LZW", lzw), ("cv2.imread TIFF raw", raw))
        }
        ours = {
            name: _run("detect", npy, args.runs, px)
            for name, px in (
                ("detect, pixel size given", pixel),
                ("detect, pixel size estimated", None),
            )
        }
        for name, r in {**base, **ours}.items():
            t = statistics.median(r["times"])  # type: ignore[arg-type]
            peak = int(r["peak_rss"])  # type: ignore[call-overload]
            print(
                f"{name:30s} {t * 1000:8.1f} ms   peak RSS {peak / 1e6:6.0f} MB "
                f"({peak / decoded:.2f} x decoded; interpreter and imports "
                f"{int(r['base_rss']) / 1e6:.0f} MB)"
            )  # type: ignore[call-overload]
        for name, r in ours.items():
            marks = r["marks"]
            err = np.array([np.subtract(marks[k], truth[k]) for k in marks])  # type: ignore[index]
            rms = float(np.sqrt(np.mean(err**2)))
            print(
                f"{name}: {len(marks)} marks, RMS error {rms:.3f} px, "  # type: ignore[arg-type]
                f"read {int(r['pixels_read']) / decoded * 100:.1f} % of the pixels"
            )  # type: ignore[call-overload]
        t_det = {n: statistics.median(r["times"]) for n, r in ours.items()}  # type: ignore[arg-type]
        for bname, b in base.items():
            tb = statistics.median(b["times"])  # type: ignore[arg-type]
            for oname, td in t_det.items():
                print(f"ratio time  {oname} / {bname}: {td / tb:.3f} (goal <= 0.5)")
        for oname, r in ours.items():
            print(
                f"ratio memory {oname} peak / decoded image: "
                f"{int(r['peak_rss']) / decoded:.2f} (goal < 1.5)"
            )  # type: ignore[call-overload]


if __name__ == "__main__":
    main()
