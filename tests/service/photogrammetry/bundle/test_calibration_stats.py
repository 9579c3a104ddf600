"""The hold rule of the self-calibration on given statistics (service.photogrammetry.bundle.
calibration_stats): which parameters are held, the note and warning for each, and the
result fields of held parameters."""

from __future__ import annotations

import numpy as np

from service.photogrammetry.bundle.calibration_stats import (
    CalibrationCorrelation,
    CalStats,
    calibration_fields,
    held_messages,
    undetermined,
)
from service.photogrammetry.bundle.problem import CALIBRATION_PARAMETERS
from service.synthetic.simulate import simulate_block

F, X0, K1, P1 = (CALIBRATION_PARAMETERS.index(p) for p in ("f", "x0", "K1", "P1"))


def _stats() -> CalStats:
    """One camera: f and x0 correlated 0.99 with the mean Z0 and the mean omega, f weakly
    determined (relative sigma 1 %), x0 well (0.1 %); K1 with a cofactor sigma of 0.95 of its
    prior's; P1 not estimated but with numbers that would hold it."""
    common = np.zeros((1, 8))
    common[0, [F, X0, P1]] = 0.99
    element = np.zeros((1, 8), dtype=np.int64)
    element[0, F], element[0, X0] = 2, 3  # Z0, omega
    sd_rel = np.zeros((1, 8))
    sd_rel[0, [F, X0, P1]] = 0.01, 0.001, 0.01
    sd_cof = np.full((1, 8), 1e-6)
    sd_cof[0, [F, K1, P1]] = 2.0, 0.95e-3, 1.0
    corr = [
        CalibrationCorrelation("#0", CALIBRATION_PARAMETERS[p], e, None, 4, r)
        for p, e, r in ((F, "Z0", 0.99), (X0, "omega", -0.99))
    ]
    return CalStats(
        sd_cofactor=sd_cof,
        sd=2 * sd_cof,
        corr=np.eye(8)[None],
        common=common,
        common_element=element,
        correlations=corr,
        condition=np.ones(1),
        sd_relative=sd_rel,
    )


def test_the_hold_rule_holds_the_undetermined_and_names_why() -> None:
    """f by the correlation rule (its information rule not applied twice), K1 by the
    information rule, x0 not (correlated but determined), P1 not (not estimated)."""
    problem = simulate_block(rng_seed=1, strips=1, images_per_strip=4).problem
    mask = np.ones((1, 8), dtype=bool)
    mask[0, P1] = False
    prior_sigma = np.full((1, 8), np.inf)
    prior_sigma[0, [F, K1, P1]] = 1.0, 1e-3, 1.0
    cs = _stats()
    held, notes = undetermined(
        problem,
        cs,
        mask,
        prior_sigma,
        hold_correlation=0.95,
        hold_sigma_fraction=0.002,
        hold_information=0.9,
    )
    assert np.flatnonzero(held[0]).tolist() == [F, K1]
    f, k1 = notes
    assert (f.parameter, f.element, f.image, f.images, f.correlation) == ("f", "Z0", None, 4, 0.99)
    assert (k1.parameter, k1.element, k1.images) == ("K1", "prior", 0)
    assert k1.correlation == np.float64(0.95e-3) / 1e-3
    # A stricter correlation threshold leaves f to the information rule (cofactor sigma 2
    # against a prior of 1); a smaller sigma fraction holds x0 by its correlation too.
    held, notes_strict = undetermined(
        problem,
        cs,
        mask,
        prior_sigma,
        hold_correlation=0.995,
        hold_sigma_fraction=0.002,
        hold_information=0.9,
    )
    assert np.flatnonzero(held[0]).tolist() == [F, K1]
    assert [(x.parameter, x.element, x.correlation) for x in notes_strict] == [
        ("f", "prior", 2.0),
        ("K1", "prior", k1.correlation),
    ]
    held, _ = undetermined(
        problem,
        cs,
        mask,
        prior_sigma,
        hold_correlation=0.95,
        hold_sigma_fraction=0.0005,
        hold_information=0.99,
    )
    assert np.flatnonzero(held[0]).tolist() == [F, X0]
    prior = np.zeros((1, 8))
    prior[0, F] = 30.0
    msgs = held_messages(problem, notes, prior, cs)
    assert "parameter f is not determined" in msgs[0]
    assert "held at its prior 30 mm" in msgs[0]
    assert "correlation +0.990 with the mean Z0 of its 4 images" in msgs[0]
    assert "flying height trap" in msgs[0]
    assert "its a-posteriori sigma is 0.95 of its prior sigma" in msgs[1]


def test_held_parameters_report_their_prior_sigma() -> None:
    """Without self-calibration no fields; with it, a parameter held with a prior reports its
    prior's sigma, the others their estimate's."""
    cs = _stats()
    mask = np.ones((1, 8), dtype=bool)
    held = np.zeros((1, 8), dtype=bool)
    assert calibration_fields(False, cs, np.zeros((1, 8)), mask, held, [], np.zeros((1, 8))) == {}
    consider = np.zeros((1, 8))
    consider[0, F] = 0.9
    held[0, F] = True
    out = calibration_fields(True, cs, np.zeros((1, 8)), mask, held, [], consider)
    sd = out["calibration_sigma"]
    assert sd[0, F] == 0.9
    np.testing.assert_array_equal(sd[0, 1:], cs.sd[0, 1:])
    assert out["calibration_held"][0].tolist() == [True] + [False] * 7
    none = calibration_fields(True, None, np.zeros((1, 8)), mask, held, [], consider)
    assert none["calibration_sigma"][0, F] == 0.9
    assert none["calibration_condition"].tolist() == [1.0]
