"""The reduced camera system's solvers (service.photogrammetry.bundle.normal_equations)
agree with each other on a 60-image block."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust


@pytest.mark.parametrize("method", ["banded", "sparse_lu", "pcg"])
def test_linear_solvers_agree(method: str) -> None:
    from service.synthetic.simulate import large_block

    p = large_block(n_images=60, rng_seed=1).problem
    g = int(np.argmax(np.abs(p.position[1] - p.position[0])))
    base = AdjustmentOptions(
        fixed_images=(0,),
        fixed_parameters=((1, g),),
        blunder_detection=False,
        compute_covariance=False,
        linear_solver="dense",
    )
    ref = adjust(p, base)
    other = adjust(p, AdjustmentOptions(**{**base.__dict__, "linear_solver": method}))
    assert other.cost == pytest.approx(ref.cost, rel=1e-10)
    assert_allclose(other.position, ref.position, atol=1e-6)
    assert_allclose(other.angles, ref.angles, atol=1e-9)
    assert [t for t, _ in other.cost_history] == sorted(t for t, _ in other.cost_history)
