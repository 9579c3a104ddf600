"""The tie points' variance component (service.photogrammetry.bundle.variance, called by the
adjust stage; formerly workers.stages.adjust.variance_factor).

Reference: a simulated block (service.photogrammetry.simulate) whose image noise is known;
adjusted with an a priori sigma three times too large, the tie group's variance factor must
come out as the true ratio 1/3, and as 1 with the right sigma.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.photogrammetry.bundle.problem import PointRole
from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.photogrammetry.bundle.variance import variance_factor
from service.photogrammetry.simulate import simulate_block


@pytest.mark.parametrize("trim", [None, 4.0])
@pytest.mark.parametrize("apriori", [1.0, 3.0])
def test_tie_variance_factor_recovers_the_true_noise(trim: float | None, apriori: float) -> None:
    block = simulate_block(rng_seed=2, image_sigma_mm=0.003, tie_points_per_image=200)
    prob = dataclasses.replace(block.problem, obs_sigma_mm=block.problem.obs_sigma_mm * apriori)
    res = adjust(prob, AdjustmentOptions(blunder_detection=True, max_rejections=0))
    tie = res.used & (np.asarray(prob.point_role)[prob.obs_point] == PointRole.TIE)
    f = variance_factor(
        residuals_mm=res.residuals_mm[tie],
        sigma_mm=prob.obs_sigma_mm[tie, 0],
        redundancy=res.redundancy_numbers[tie],
        trim=trim,
    )
    assert f is not None
    # ~2000 tie observations: the estimate's relative standard error is ~2 % (MAD: ~3 %).
    assert f == pytest.approx(1.0 / apriori, rel=0.08)


def test_trimmed_factor_ignores_blunders() -> None:
    """20 blunders of 20 sigma among the tie measurements: the plain factor is inflated (by
    about sqrt(1 + 20 * 400 / 4000) = 1.7, more with their leak into the other rays of their
    points), the trimmed one (at the data snooping's critical value) stays within 20 % of the
    true 1: the leak remains, and the stage's later passes, after data snooping, remove it."""
    block = simulate_block(
        rng_seed=3, image_sigma_mm=0.003, tie_points_per_image=200, image_blunders=20
    )
    prob = block.problem
    res = adjust(prob, AdjustmentOptions(blunder_detection=True, max_rejections=0))
    tie = res.used & (np.asarray(prob.point_role)[prob.obs_point] == PointRole.TIE)
    args = dict(
        residuals_mm=res.residuals_mm[tie],
        sigma_mm=prob.obs_sigma_mm[tie, 0],
        redundancy=res.redundancy_numbers[tie],
    )
    plain = variance_factor(**args)
    trimmed = variance_factor(**args, trim=4.5)
    assert plain is not None
    assert plain > 1.5  # 2.16
    assert trimmed is not None
    assert 0.95 < trimmed < 1.2  # 1.14


def test_variance_factor_needs_redundancy() -> None:
    v = np.ones((4, 2))  # 8 components: fewer than 10
    assert (
        variance_factor(residuals_mm=v, sigma_mm=np.ones(4), redundancy=np.full((4, 2), 0.5))
        is None
    )
    assert (
        variance_factor(residuals_mm=v, sigma_mm=np.ones(4), redundancy=np.zeros((4, 2)), trim=4.0)
        is None
    )
