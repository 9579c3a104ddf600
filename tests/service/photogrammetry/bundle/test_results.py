"""The adjusted block's results on plain arrays (service.photogrammetry.bundle.results):
residuals of measured points by hand-made cases of the component rules, standard deviations
against the diagonals of explicit covariance matrices, the RMS against its definition."""

from __future__ import annotations

import numpy as np
import pytest

from service.photogrammetry.bundle.results import (
    point_residuals,
    residual_components,
    rms,
    standard_deviations,
)


def test_a_component_has_a_residual_when_given_kept_and_determined() -> None:
    given = [[True, True, True], [True, True, False], [False, False, True], [True, True, True]]
    left_out = [[False, False, True], [False, False, False], [False, False, False]] + [[False] * 3]
    determined = [True, True, True, False]  # the last: a check point not intersected
    has = residual_components(given=given, left_out=left_out, determined=determined)
    assert has.tolist() == [
        [True, True, False],  # Z left out of the control by the control point test
        [True, True, False],  # a planimetric point: no Z given
        [False, False, True],  # a height point
        [False, False, False],
    ]


def test_residuals_are_adjusted_minus_given_and_nan_without_one() -> None:
    rng = np.random.default_rng(4)
    adjusted = rng.normal(size=(5, 3)) * 100
    given = adjusted + rng.normal(size=(5, 3)) * 0.05
    given[1, 2] = np.nan  # not given: no residual whatever the mask of the others
    has = np.ones((5, 3), dtype=bool)
    has[1, 2] = has[3] = False
    v = point_residuals(adjusted=adjusted, given=given, has_residual=has)
    assert np.array_equal(v[has], (adjusted - given)[has])  # bit for bit
    assert np.isnan(v[~has]).all()
    assert v.shape == (5, 3)
    assert point_residuals(
        adjusted=np.zeros((0, 3)), given=np.zeros((0, 3)), has_residual=np.zeros((0, 3), bool)
    ).shape == (0, 3)


def test_bad_shapes_are_named() -> None:
    with pytest.raises(ValueError, match="determined"):
        residual_components(given=np.ones((2, 3)), left_out=np.zeros((2, 3)), determined=[True])
    with pytest.raises(ValueError, match="has_residual"):
        point_residuals(adjusted=np.zeros((2, 3)), given=np.zeros((2, 3)), has_residual=[True])
    with pytest.raises(ValueError, match="covariance"):
        standard_deviations(np.zeros((2, 3, 2)))


def test_standard_deviations_are_the_roots_of_the_diagonals() -> None:
    rng = np.random.default_rng(5)
    a = rng.normal(size=(4, 6, 6))
    cov = a @ np.transpose(a, (0, 2, 1))
    cov[2, 1, 1] = -1e-18  # rounding below zero: zero
    s = standard_deviations(cov)
    want = np.array([[np.sqrt(max(cov[n, k, k], 0.0)) for k in range(6)] for n in range(4)])
    assert np.array_equal(s, want)
    assert s[2, 1] == 0.0


def test_rms() -> None:
    assert rms([3.0, -4.0]) == pytest.approx(np.sqrt(12.5))
    assert rms(np.array([[1.0, -1.0], [1.0, 1.0]])) == 1.0
