"""Our bundle adjustment and pycolmap's Ceres adjustment give the same solution.

Same observations, same start values, no control, the gauge fixed the same way up to the one
remaining scale about image 0's centre (bench/ceres_baseline.py, "Gauge"), which is aligned
before comparing. Ceres runs with pycolmap's tolerances, which converge to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.ceres_baseline import align_scale, solve_ceres
from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.synthetic.simulate import large_block

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("n_images", [20, 60])
def test_same_solution_as_ceres(n_images: int) -> None:
    block = large_block(n_images=n_images, rng_seed=3)
    p = block.problem
    gauge = int(np.argmax(np.abs(p.position[1] - p.position[0])))
    ours = adjust(
        p,
        AdjustmentOptions(
            fixed_images=(0,),
            fixed_parameters=((1, gauge),),
            blunder_detection=False,
            compute_covariance=False,
        ),
    )
    ceres = solve_ceres(problem=p, settings="pycolmap")
    # Equal final cost: v'Pv = 2 * Ceres' cost when the pixel is the image sigma.
    assert ours.cost == pytest.approx(2 * ceres.final_cost, rel=1e-9)
    s, pos, pts = align_scale(
        centre=ours.position[0],
        position=ceres.position,
        points=ceres.points,
        reference_position=ours.position,
        reference_points=ours.points,
    )
    assert abs(s - 1) < 1e-3  # the two gauges differ by a tiny scale only
    extent = np.ptp(ours.points, axis=0).max()
    assert np.abs(pos - ours.position).max() < 1e-8 * extent  # measured ~1e-9
    assert np.abs(pts - ours.points).max() < 1e-8 * extent
    d_ang = np.angle(np.exp(1j * (ceres.angles - ours.angles)))
    assert np.abs(d_ang).max() < 1e-8  # rad
