"""The residuals and linearisation (service.photogrammetry.bundle.linearize) refuse a point
behind its image, named."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.photogrammetry.errors import DegenerateConfiguration
from service.synthetic.simulate import simulate_block


def test_a_point_behind_an_image_is_named() -> None:
    """An image started looking up (omega 1 rad off) puts its points behind it: the error
    names the image and a point."""
    b = simulate_block(rng_seed=1, strips=2, images_per_strip=4)
    ang = np.array(b.problem.angles)
    ang[5, 0] += 1.0
    p = dataclasses.replace(b.problem, angles=ang)
    with pytest.raises(DegenerateConfiguration, match=rf"in image '{p.image_names[5]}'\)"):
        adjust(p, AdjustmentOptions(blunder_detection=False))
