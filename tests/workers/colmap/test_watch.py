"""workers.colmap.watch: cancellation inside pycolmap's extraction, matching and mapping."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.workers.colmap.conftest import CAMERA, FAST, THREADS, Extracted, Scene, copy_db
from workers.colmap import Cancelled, extract_features, match, reconstruct
from workers.colmap.types import MapperOptions, MatchOptions

pytestmark = pytest.mark.slow


def _cancel_after(seconds: float) -> tuple[Callable[[], bool], list[float]]:
    """A cancel check that says yes after ``seconds``, and only when asked from another thread
    than the test's (the helper thread or pycolmap's callback: pycolmap is running)."""
    start = time.perf_counter()
    fired: list[float] = []
    lock = threading.Lock()

    def cancel() -> bool:
        now = time.perf_counter()
        if now - start < seconds or threading.current_thread() is threading.main_thread():
            return bool(fired)
        with lock:
            if not fired:
                fired.append(now)
        return True

    return cancel, fired


def test_cancel_mapping_within_a_second(
    scene: Scene, matched: tuple[Path, object], tmp_path: Path
) -> None:
    cancel, fired = _cancel_after(0.1)
    with pytest.raises(Cancelled, match="mapping"):
        reconstruct(
            database_path=matched[0],
            image_dir=scene.image_dir,
            output_dir=tmp_path,
            options=MapperOptions(num_threads=THREADS),
            cancel=cancel,
        )
    assert fired
    assert time.perf_counter() - fired[0] < 1.0


def test_cancel_matching_and_extraction(scene: Scene, extracted: Extracted, tmp_path: Path) -> None:
    cancel, fired = _cancel_after(0.3)
    with pytest.raises(Cancelled, match="matching"):
        match(
            database_path=copy_db(extracted, tmp_path),
            strategy="exhaustive",
            options=MatchOptions(num_threads=THREADS, block_size=5),
            cancel=cancel,
        )
    # pycolmap looks at its token once a second, then finishes the block in progress
    # (measured 0.5-1.0 s)
    assert fired
    assert time.perf_counter() - fired[0] < 1.5

    cancel, fired = _cancel_after(0.3)
    with pytest.raises(Cancelled, match="feature extraction"):
        extract_features(
            database_path=tmp_path / "cx.db",
            image_dir=scene.image_dir,
            images=scene.inputs(),
            cameras={"cam": CAMERA},
            options=FAST,
            cancel=cancel,
        )
    # ... and finishes the images in progress (~0.3 s each here; measured 0.4-1.3 s in all)
    assert fired
    assert time.perf_counter() - fired[0] < 2.5

    with pytest.raises(Cancelled):  # already cancelled: nothing runs
        match(database_path=extracted.database, strategy="exhaustive", cancel=lambda: True)
