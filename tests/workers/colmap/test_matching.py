"""workers.colmap.matching: the pairs tried and verified by each strategy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.workers.colmap.conftest import THREADS, Extracted, Scene, copy_db
from workers.colmap.matching import match
from workers.colmap.types import ColmapInputError, MatchOptions

pytestmark = pytest.mark.slow


def test_exhaustive_pairs(scene: Scene, matched: tuple[Path, object]) -> None:
    _, rep = matched
    n = len(scene.names)
    assert rep.pairs_tried == n * (n - 1) // 2
    verified = set(rep.inliers())
    # Strip neighbours (60 % overlap) and second neighbours (20 %) are verified ...
    for names in (scene.strip, scene.group):
        for k in range(len(names) - 1):
            assert (names[k], names[k + 1]) in verified
    # ... and nothing across grounds.
    grounds = {n: n[0] for n in scene.names}
    assert all(grounds[a] == grounds[b] for a, b in verified)
    assert rep.isolated_images == (scene.stray,)
    assert min(rep.inliers()[(scene.strip[0], scene.strip[1])], 10**9) > 300


def test_sequential_pairs(scene: Scene, extracted: Extracted, tmp_path: Path) -> None:
    order = [*scene.strip, *scene.group, scene.stray]
    rep = match(
        database_path=copy_db(extracted, tmp_path),
        strategy="sequential",
        order=order,
        options=MatchOptions(overlap=2, num_threads=THREADS),
    )
    idx = {n: i for i, n in enumerate(rep.image_names)}
    expected = {
        tuple(sorted((idx[order[i]], idx[order[j]])))
        for i in range(len(order))
        for j in range(i + 1, min(i + 3, len(order)))
    }
    assert rep.pairs_tried == len(expected) == 2 * len(order) - 3
    assert {tuple(p) for p in rep.pairs.tolist()} == expected
    verified = set(rep.inliers())
    assert all((scene.strip[k], scene.strip[k + 1]) in verified for k in range(5))
    assert rep.isolated_images == (scene.stray,)
    with pytest.raises(ColmapInputError, match=r"not in the database: nope\.png"):
        match(database_path=extracted.database, strategy="sequential", order=["nope.png"])
    with pytest.raises(ColmapInputError, match="database images not listed"):
        match(database_path=extracted.database, strategy="sequential", order=scene.strip)


def test_spatial_pairs(scene: Scene, extracted: Extracted, tmp_path: Path) -> None:
    # Approximate positions: the true centres, groups B and C moved far apart.
    shift = {"a": 0.0, "b": 10_000.0, "s": 20_000.0}
    pos = {n: tuple(C + [shift[n[0]], 0, 0]) for n, (_, C) in scene.truth.items()}
    rep = match(
        database_path=copy_db(extracted, tmp_path),
        strategy="spatial",
        positions=pos,
        options=MatchOptions(max_neighbours=2, max_pair_distance=700.0, num_threads=THREADS),
    )
    # Independent reference: brute-force distances.
    names = rep.image_names
    xyz = np.array([pos[n] for n in names])
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    expected = set()
    for i in range(len(names)):
        for j in np.argsort(d[i])[1:3]:
            if d[i, j] <= 700.0:
                expected.add(tuple(sorted((i, int(j)))))
    assert {tuple(p) for p in rep.pairs.tolist()} == expected
    # strip A: 5 neighbours + (a0, a2) + (a3, a5); group B: 3; the stray image: none
    assert rep.pairs_tried == len(expected) == 10
    assert rep.pairs_verified == 10  # all overlap by 20 % or more
    assert rep.isolated_images == (scene.stray,)
