"""Benchmark of the core library against OpenCV on the same inputs.

Prints, for projecting 1e6 points into one image and for intersecting 1e5 points from two
images, the median wall time of several runs of ours and of the baseline and their ratio
(ours / baseline; goal <= 1). Baselines: ``cv2.projectPoints`` (no distortion) and
``cv2.triangulatePoints`` (linear DLT; ours also iterates Gauss-Newton on the collinearity
equations and returns the covariance of every point, so it does strictly more work).

Run: ``make bench`` or ``.venv/bin/python bench/core.py [--runs N]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np

from service.photogrammetry.collinearity import project
from service.photogrammetry.intersection import intersect
from service.photogrammetry.rotation import cam_from_world_from_rotation, rotation_matrix

F = 152.0


def _median_time(fn: Callable[[], object], runs: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_project(n: int, runs: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    R = rotation_matrix(0.02, -0.03, 1.2)
    C = np.array([0.0, 0.0, 1500.0])
    X = rng.uniform([-800, -800, 0], [800, 800, 200], (n, 3))
    R_cw = cam_from_world_from_rotation(R)
    rvec, _ = cv2.Rodrigues(R_cw)
    tvec = -R_cw @ C
    K = np.array([[F, 0, 0], [0, F, 0], [0, 0, 1.0]])
    ours = _median_time(lambda: project(object_xyz=X, position=C, rotation=R, focal_mm=F), runs)
    base = _median_time(lambda: cv2.projectPoints(X, rvec, tvec, K, None), runs)
    return ours, base


def bench_intersect(n: int, runs: int) -> tuple[float, float]:
    rng = np.random.default_rng(1)
    C = np.array([[0.0, 0, 1000], [400.0, 0, 1000]])
    R = rotation_matrix([0.01, -0.01], [0.02, 0.0], [0.0, 0.01])
    X = rng.uniform([-100, -300, -50], [500, 300, 50], (n, 3))
    pi = np.repeat(np.arange(n), 2)
    ii = np.tile(np.arange(2), n)
    xy = project(object_xyz=X[pi], position=C[ii], rotation=R[ii], focal_mm=F)
    xy += rng.normal(0, 0.003, xy.shape)
    Ps = []
    for k in range(2):
        R_cw = cam_from_world_from_rotation(R[k])
        Ps.append(np.column_stack([R_cw, -R_cw @ C[k]]))
    uv = [np.column_stack([xy[ii == k, 0] / F, -xy[ii == k, 1] / F]).T.copy() for k in range(2)]

    def ours() -> object:
        return intersect(
            image_mm=xy, point_index=pi, image_index=ii, position=C, rotation=R, focal_mm=F
        )

    def base() -> object:
        Xh = cv2.triangulatePoints(Ps[0], Ps[1], uv[0], uv[1])
        return Xh[:3] / Xh[3]

    return _median_time(ours, runs), _median_time(base, runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7, help="timed runs per case (median)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(f"{'case':38s} {'ours s':>9s} {'baseline s':>11s} {'ratio':>7s}  baseline")
    for name, (ours, base), baseline in (
        ("project 1e6 points, one image", bench_project(1_000_000, args.runs), "cv2.projectPoints"),
        (
            "intersect 1e5 points, two images",
            bench_intersect(100_000, args.runs),
            "cv2.triangulatePoints",
        ),
    ):
        print(f"{name:38s} {ours:9.4f} {base:11.4f} {ours / base:7.2f}  {baseline}")


if __name__ == "__main__":
    main()
