"""The diagnosis of a failed adjustment (service.photogrammetry.bundle.diagnostics): the
largest updates, the drift and the weakest directions of the reduced system, named."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from service.photogrammetry.bundle.diagnostics import BundleNoConvergence
from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.photogrammetry.errors import NoConvergence
from service.synthetic.simulate import simulate_block
from tests.service.photogrammetry.bundle.blocks import ALL, consumer_block, distorted


def test_divergence_names_the_image_started_upside_down() -> None:
    """One image of a 2 x 4 film block started with kappa 180 deg off: the adjustment stops
    (BundleNoConvergence, a NoConvergence) within 20 iterations, and the largest updates of
    its last step are that image's."""
    b = simulate_block(rng_seed=1, strips=2, images_per_strip=4)
    ang = np.array(b.problem.angles)
    ang[5, 2] += np.pi
    p = dataclasses.replace(b.problem, angles=ang)
    t0 = time.perf_counter()
    with pytest.raises(NoConvergence) as info:
        adjust(p, AdjustmentOptions(blunder_detection=False))
    elapsed = time.perf_counter() - t0
    exc = info.value
    assert isinstance(exc, BundleNoConvergence)
    d = exc.diagnosis
    assert d.iterations <= 20
    name = p.image_names[5]
    assert all(f"image '{name}'" in u.parameter for u in d.largest_updates[:3])
    assert f"image '{name}'" in str(exc)
    print(f"stopped after {d.iterations} iterations, {elapsed:.2f} s: {d.reason}")


def test_crawl_along_an_undetermined_focal_length_is_named() -> None:
    """The flat block with f free and the hold rule off, 30 iterations allowed: the run stops
    as crawling well before the limit (iteration 12), names f as the calibration parameter
    with the largest update, the flying heights (Z0) as the images' largest updates, and the
    weakest direction of the reduced system is the common Z0 of the images with f."""
    b, k1 = consumer_block(1)
    p = distorted(b, k1, focal_mm=[30.3])
    o = AdjustmentOptions(
        blunder_detection=False, self_calibration=ALL, hold_undetermined=False, max_iterations=30
    )
    with pytest.raises(BundleNoConvergence) as info:
        adjust(p, o)
    d = info.value.diagnosis
    assert d.iterations < 25
    assert "crawling" in d.reason
    cal = [u.parameter for u in d.largest_updates if u.parameter.startswith("camera")]
    assert cal[0] == "camera '#0' f", d.largest_updates
    assert d.largest_updates[0].parameter.endswith(" Z0"), d.largest_updates
    assert d.condition is not None
    assert d.condition > 1e6
    weakest = d.weakest_directions[0]
    assert "camera '#0' f" in weakest, weakest
    assert "Z0 of" in weakest, weakest


def test_sparse_eigen_directions_agree_with_the_dense_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The weakest directions of a large block's reduced system (shift-invert Lanczos on the
    sparse system) equal the dense decomposition's (forced here on a small block)."""
    import service.photogrammetry.bundle.diagnostics as diagnostics_module

    b, k1 = consumer_block(1)
    p = distorted(b, k1, focal_mm=[30.3])
    o = AdjustmentOptions(
        blunder_detection=False, self_calibration=ALL, hold_undetermined=False, max_iterations=30
    )
    with pytest.raises(BundleNoConvergence) as dense:
        adjust(p, o)
    monkeypatch.setattr(diagnostics_module, "DENSE_EIGEN_LIMIT", 0)
    with pytest.raises(BundleNoConvergence) as sparse:
        adjust(p, o)
    a, s = dense.value.diagnosis, sparse.value.diagnosis
    assert a.condition is not None
    assert s.condition == pytest.approx(a.condition, rel=1e-6)
    assert s.weakest_directions == a.weakest_directions
