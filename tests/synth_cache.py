"""Synthetic blocks made once per test session (the ``synth_blocks`` fixture of conftest.py).

Rendering is most of the cost of a synthetic block (a 2 x 4 film block of 1000 px scans takes
30-50 s on two cores) and several slow test modules use the same block: :meth:`SynthCache.block`
writes each set of :func:`workers.synth.write_block` options once, under pytest's temporary
folder, keyed by the options. The folder it gives is shared: a test that changes a block
copies it first.

:meth:`SynthCache.tables` gives a block's tables (points.csv, observations.csv, truth/) without
rendering its images (they are blank), for tests that take only the control of a block of
other control options: write_block renders the images with their own random stream (seed and
image index, ``render_image(seed=...)``) and draws the measurement noise from another
(``SeedSequence([seed, 5, 2])``), so nothing in the tables depends on the pixels.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
from numpy.typing import NDArray

from workers.synth import write_block

#: The 2 x 4 film block of 1000 px scans that test_pipeline, test_variance_pipeline and
#: test_serve run (rendered once).
FILM_2X4: dict[str, Any] = {
    "seed": 3,
    "strips": 2,
    "images_per_strip": 4,
    "camera": "film",
    "scan_px": 1000,
}


def _key(kind: str, options: dict[str, Any]) -> str:
    text = json.dumps([kind, options], sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _blank(*, shape: tuple[int, int], film: object = None, **_: Any) -> NDArray[np.uint8]:
    """What write_block writes instead of a rendered image (tables only)."""
    return np.zeros(shape, dtype=np.uint8)


class SynthCache:
    """Blocks of :func:`workers.synth.write_block` by options, each written once (module text)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.made: list[str] = []  # the keys written (not found) in this session

    def _get(self, kind: str, options: dict[str, Any]) -> Path:
        key = _key(kind, options)
        out = self.root / key / "block"
        if not (out / "truth" / "block.json").is_file():
            if kind == "tables":
                with mock.patch("workers.synth.render_image", _blank):
                    write_block(out, **options)
            else:
                write_block(out, **options)
            self.made.append(key)
        return out

    def block(self, **options: Any) -> Path:
        """The block folder of ``write_block(**options)`` (shared: copy it to change it)."""
        return self._get("block", options)

    def tables(self, **options: Any) -> Path:
        """The folder of ``write_block(**options)`` with blank images: only its tables count."""
        return self._get("tables", options)
