"""Benchmark: what the upload's image check (service.storage.inspect_image) costs on a large scan.

A 10000 x 10000 grey TIFF (8 and 16 bit, OpenCV's default LZW and uncompressed) is written
once into a temporary folder. Measured for each, as medians of ``--runs``:

- header: reading the size from the first IFD, without decoding (``_header_size``);
- check: the whole ``inspect_image`` as the upload runs it (header, the full decode in the
  decoding process, the size compared), with the decoding process already started;
- baseline: ``cv2.imread`` of the file in this process, as the interior stage reads it (grey),
  the decode that the check cannot avoid;
- peak: the decoding process's peak resident memory (VmHWM) after decoding that file, less
  that of a decoding process after a 10 x 10 TIFF (its own: Python, numpy, OpenCV), in bytes
  a pixel (the decoded grey image is 1).

Printed: the times, the check's overhead over the baseline (the check minus the decode:
process hand-over, header, messages), and the peak memory. The files sit in the page cache
(just written), so the decode is CPU-bound. The first call's process start is printed apart.

Run: ``.venv/bin/python bench/upload_check.py [--size 10000] [--runs 3]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _peak(path: str, fmt: str) -> str:
    """In the decoding process: decode as the check does, then this process's VmHWM (bytes,
    as a string: what the decoding process returns for a refusal, here only a number)."""
    from service.storage import _decode_size

    wh = _decode_size(path, fmt)
    assert isinstance(wh, tuple), wh
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return str(int(line.split()[1]) * 1024)
    return "0"


def _median(f: Callable[[], object], runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    import cv2

    from service import storage as st

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=10000)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    n = args.size
    with tempfile.TemporaryDirectory() as tmp:
        files = []
        ramp = np.arange(n, dtype=np.uint32)[None, :] + np.arange(n, dtype=np.uint32)[:, None]
        for bits in (8, 16):
            img = (ramp % 251).astype(np.uint8) if bits == 8 else (ramp * 7).astype(np.uint16)
            for comp, flag in (("LZW", 5), ("raw", 1)):
                p = Path(tmp) / f"grey{bits}_{comp}.tif"
                assert cv2.imwrite(str(p), img, [cv2.IMWRITE_TIFF_COMPRESSION, flag])
                files.append((f"{bits}-bit grey, {comp}", p))
            del img
        del ramp
        tiny = Path(tmp) / "tiny.tif"
        assert cv2.imwrite(str(tiny), np.zeros((10, 10), np.uint8))
        own = int(str(st._decode_isolated(tiny, "tiff", _peak, max_pixels=n * n + 99)))
        print(f"decoding process's own peak: {own / 1e6:.0f} MB")
        t0 = time.perf_counter()
        st._decode_isolated(files[0][1], "tiff")
        print(f"decoding process start + first decode: {time.perf_counter() - t0:.2f} s")
        print(f"{n} x {n} px; medians of {args.runs} runs")
        print(f"{'file':22s} {'MB':>7s} {'header':>9s} {'check':>8s} {'imread':>8s} "
              f"{'overhead':>9s} {'peak':>8s}")  # fmt: skip
        for i, (label, p) in enumerate(files):
            # a fresh decoding process for this file (the pool restarts when the limit changes),
            # so that its peak is this file's
            peak = int(str(st._decode_isolated(p, "tiff", _peak, max_pixels=n * n + i + 1)))
            st.inspect_image(p, name=p.name)  # the decoding process of the default limit, started
            header = _median(lambda p=p: st._header_size(p), args.runs)
            check = _median(lambda p=p: st.inspect_image(p, name=p.name), args.runs)
            base = _median(lambda p=p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), args.runs)
            print(
                f"{label:22s} {p.stat().st_size / 1e6:7.1f} {header * 1e3:7.2f}ms "
                f"{check:7.2f}s {base:7.2f}s {check - base:+8.2f}s "
                f"{(peak - own) / n / n:6.2f}B/px"
            )


if __name__ == "__main__":
    main()
