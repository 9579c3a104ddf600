"""workers.pairs on plain lists and arrays, against brute-force references (no pycolmap)."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from workers.pairs import exhaustive_pairs, sequential_pairs, spatial_pairs

ROOT = Path(__file__).resolve().parents[2]


def _brute_spatial(
    names: list[str], xyz: np.ndarray, k: int, limit: float | None, ignore_z: bool
) -> list[tuple[str, str]]:
    """Each point's k nearest others (all distances, argsort), nearer than the limit, each pair
    once as (earlier, later) and sorted by index."""
    p = xyz[:, :2] if ignore_z else xyz
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    out = set()
    for i in range(len(names)):
        for j in np.argsort(d[i], kind="stable")[1 : k + 1]:
            if limit is None or d[i, j] < limit:
                out.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(out)]


def test_exhaustive_pairs() -> None:
    names = ["c", "a", "b", "d"]
    assert exhaustive_pairs(names) == list(itertools.combinations(names, 2))
    assert exhaustive_pairs(["a"]) == []
    assert exhaustive_pairs([]) == []


def test_sequential_pairs() -> None:
    order = [f"i{k}" for k in range(7)]
    for overlap in (1, 2, 3, 6, 10):
        expected = [
            (order[i], order[j])
            for i, j in itertools.combinations(range(len(order)), 2)
            if j - i <= overlap
        ]
        assert sequential_pairs(order, overlap=overlap) == expected
    # n images, overlap 2: 2n - 3 pairs
    assert len(sequential_pairs(order, overlap=2)) == 2 * len(order) - 3
    assert sequential_pairs(order, overlap=1) == list(itertools.pairwise(order))
    # the given order, not the names' order
    assert sequential_pairs(["b", "a", "c"], overlap=1) == [("b", "a"), ("a", "c")]


@pytest.mark.parametrize("ignore_z", [False, True])
@pytest.mark.parametrize("limit", [None, 150.0, 400.0])
@pytest.mark.parametrize("k", [1, 3, 8])
def test_spatial_pairs_against_brute_force(k: int, limit: float | None, ignore_z: bool) -> None:
    rng = np.random.default_rng(11)
    n = 40
    # a block of 4 strips of 10, jittered, heights varying by 200 m (so ignore_z matters)
    xyz = np.column_stack(
        [
            np.tile(np.arange(10) * 120.0, 4) + rng.normal(0, 15, n),
            np.repeat(np.arange(4) * 250.0, 10) + rng.normal(0, 15, n),
            rng.uniform(500, 700, n),
        ]
    )
    names = [f"img{k:02d}" for k in rng.permutation(n)]
    got = spatial_pairs(names, xyz, max_neighbours=k, max_distance=limit, ignore_z=ignore_z)
    assert got == _brute_spatial(names, xyz, k, limit, ignore_z)
    index = {name: i for i, name in enumerate(names)}
    assert all(index[a] < index[b] for a, b in got)
    assert len(set(got)) == len(got)


def test_spatial_pairs_small_cases() -> None:
    xyz = [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [9.0, 0.0, 100.0]]
    # a neighbour nearer than the limit is kept, one at exactly the limit (5.0) is not
    assert spatial_pairs(["a", "b", "c"], xyz, max_neighbours=2, max_distance=5.001) == [("a", "b")]
    assert spatial_pairs(["a", "b", "c"], xyz, max_neighbours=2, max_distance=5.0) == []
    # c is 100 m up: near a and b only in plan
    assert spatial_pairs(["a", "b", "c"], xyz, max_neighbours=1, max_distance=10.0) == [("a", "b")]
    assert spatial_pairs(
        ["a", "b", "c"], xyz, max_neighbours=2, max_distance=10.0, ignore_z=True
    ) == [("a", "b"), ("a", "c"), ("b", "c")]
    # more neighbours asked for than there are images; one image
    assert spatial_pairs(["a", "b"], xyz[:2], max_neighbours=20) == [("a", "b")]
    assert spatial_pairs(["a"], xyz[:1], max_neighbours=5) == []
    with pytest.raises(ValueError, match=r"xyz: expected \(3, 3\)"):
        spatial_pairs(["a", "b", "c"], xyz[:2], max_neighbours=2)


def test_pairs_import_no_pycolmap() -> None:
    """Pair selection stays usable without pycolmap (pyproject's import contracts too)."""
    code = "import sys, workers.pairs\nraise SystemExit(1 if 'pycolmap' in sys.modules else 0)\n"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
