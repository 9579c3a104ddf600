"""Variance components and control point tests (service.photogrammetry.bundle.variance).

References: linear models with known group sigmas (closed-form least squares), a Gaussian
leave-one-out on plain arrays, scipy's truncated normal distribution, and seeded synthetic
blocks (service.synthetic.simulate) whose truth and noise are known.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.stats import truncnorm

from service.photogrammetry.bundle.problem import BundleProblem, PointRole
from service.photogrammetry.bundle.solver import (
    AdjustmentOptions,
    BundleResult,
    adjust,
)
from service.photogrammetry.bundle.variance import (
    GroupResiduals,
    adjust_with_variance_components,
    control_point_tests,
    group_factor,
    iterate_variance_components,
    truncated_normal_variance,
    variance_factor,
)
from service.photogrammetry.errors import ShapeMismatch
from service.synthetic.simulate import SyntheticBlock, simulate_block

# ----------------------------------------------------------------------------------------------
# Plain arrays.


@pytest.mark.parametrize("c", [2.0, 3.29, 4.5])
def test_truncated_normal_variance_matches_scipy(c: float) -> None:
    assert truncated_normal_variance(c) == pytest.approx(float(truncnorm.var(-c, c)), rel=1e-12)
    assert truncated_normal_variance(np.inf) == 1.0


def _linear_model(seed: int, sigma: tuple[float, float], n: tuple[int, int] = (200, 100)):
    """A linear model y = A x + e with two groups of known sigmas."""
    rng = np.random.default_rng(seed)
    m = n[0] + n[1]
    A = rng.normal(size=(m, 12))
    group = np.repeat([0, 1], n)
    true_sigma = np.where(group == 0, sigma[0], sigma[1])
    y = A @ rng.normal(size=12) + rng.normal(size=m) * true_sigma
    return A, y, group


def _least_squares_evaluate(A: np.ndarray, y: np.ndarray, group: np.ndarray):
    """``evaluate`` of iterate_variance_components for a weighted linear least squares fit
    with a priori sigma 1 in both groups: residuals and redundancy numbers
    ``r = diag(I - A N^-1 A' P)`` in closed form."""

    def evaluate(factors: Mapping[str, float]):
        s = np.where(group == 0, factors["a"], factors["b"])
        Aw, yw = A / s[:, None], y / s
        N = Aw.T @ Aw
        x = np.linalg.solve(N, Aw.T @ yw)
        u = yw - Aw @ x
        r = 1.0 - np.einsum("ij,jk,ik->i", Aw, np.linalg.inv(N), Aw)
        out = {
            g: GroupResiduals(whitened=u[group == k], redundancy=r[group == k])
            for k, g in enumerate("ab")
        }
        return out, None, True, None

    return evaluate


def test_linear_model_recovers_the_group_sigmas() -> None:
    """True sigmas 1 and 3 with both a priori 1: the estimates within three standard errors
    (sqrt(1 / (2 r_g)) relative) after iterating, the last update within the tolerance."""
    A, y, group = _linear_model(0, (1.0, 3.0))
    est = iterate_variance_components(
        evaluate=_least_squares_evaluate(A, y, group), groups=("a", "b"), tolerance=1e-4
    )
    assert est.settled
    assert 2 < est.runs < 30
    rows = {c.group: c for c in est.components}
    for g, truth in (("a", 1.0), ("b", 3.0)):
        se = truth * np.sqrt(1.0 / (2.0 * rows[g].redundancy))
        assert abs(est.factors[g] - truth) < 3 * se, (g, est.factors[g])
        assert rows[g].applied
        assert rows[g].posterior_factor == pytest.approx(1.0, abs=1e-4)
    # The redundancy is shared by the groups: the shares add up to 1, the sum to m - u.
    assert sum(c.redundancy for c in est.components) == pytest.approx(300 - 12)
    assert sum(c.redundancy_share for c in est.components) == pytest.approx(1.0)


def test_monte_carlo_bias_and_spread_of_the_estimator() -> None:
    """300 seeded linear models: the iterated estimate of each variance is unbiased (mean of
    s_g^2 / sigma_g^2 within 3 standard errors of 1) and its spread is sqrt(2 / r_g) (within
    15 %), the BIQUE's (Koch 1999, sec. 3.7)."""
    ratios: dict[str, list[float]] = {"a": [], "b": []}
    red: dict[str, list[float]] = {"a": [], "b": []}
    truth = {"a": 0.5, "b": 2.0}
    for seed in range(300):
        A, y, group = _linear_model(seed, (truth["a"], truth["b"]), n=(120, 60))
        est = iterate_variance_components(
            evaluate=_least_squares_evaluate(A, y, group), groups=("a", "b"), tolerance=1e-3
        )
        for c in est.components:
            ratios[c.group].append((est.factors[c.group] / truth[c.group]) ** 2)
            red[c.group].append(c.redundancy)
    for g in "ab":
        v = np.array(ratios[g])
        spread = np.sqrt(2.0 / np.mean(red[g]))
        assert abs(v.mean() - 1.0) < 3 * spread / np.sqrt(v.size), (g, v.mean())
        assert v.std() == pytest.approx(spread, rel=0.15), (g, v.std(), spread)


def test_group_without_enough_redundancy_keeps_its_sigma() -> None:
    """14 observations (redundancy about 13 < 20): sigma 1.2 against 1 a priori keeps the
    a priori sigma; sigma 3 proves it too small (chi-square test) and is estimated."""
    A, y, group = _linear_model(1, (1.0, 1.2), n=(200, 14))
    est = iterate_variance_components(
        evaluate=_least_squares_evaluate(A, y, group), groups=("a", "b"), min_redundancy=20.0
    )
    rows = {c.group: c for c in est.components}
    assert rows["a"].applied
    assert not rows["b"].applied
    assert est.factors["b"] == 1.0
    assert "too little redundancy" in rows["b"].note
    assert rows["b"].factor is not None  # estimated and reported, not applied
    A, y, group = _linear_model(1, (1.0, 3.0), n=(200, 14))
    est = iterate_variance_components(
        evaluate=_least_squares_evaluate(A, y, group), groups=("a", "b"), min_redundancy=20.0
    )
    assert {c.group: c for c in est.components}["b"].applied
    assert est.factors["b"] == pytest.approx(3.0, rel=0.4)
    fixed = iterate_variance_components(
        evaluate=_least_squares_evaluate(A, y, group), groups=("a", "b"), fixed=("a",)
    )
    assert fixed.factors["a"] == 1.0
    assert "fixed" in {c.group: c for c in fixed.components}["a"].note


def test_trimmed_factor_leaves_out_blunders_and_their_points() -> None:
    """Clean unit-sigma residuals with redundancy 0.5 per component, 50 points of 4
    components; one point carries a blunder of 20 sigma in one component and 3 sigma
    smeared onto the others: the component trim alone keeps the smear, the point-wise test
    removes it."""
    rng = np.random.default_rng(7)
    r = np.full(200, 0.5)
    u = rng.normal(size=200) * np.sqrt(r)
    cluster = np.repeat(np.arange(50), 4)
    u[:4] += np.array([20.0, 3.0, -3.0, 3.0]) * np.sqrt(r[:4])
    plain = group_factor(whitened=u, redundancy=r)
    trimmed = group_factor(whitened=u, redundancy=r, trim=4.0)
    by_point = group_factor(whitened=u, redundancy=r, trim=4.0, cluster=cluster)
    clean = group_factor(whitened=u[4:], redundancy=r[4:])
    assert plain is not None
    assert trimmed is not None
    assert by_point is not None
    assert clean is not None
    assert plain.factor > 1.4
    assert trimmed.factor > clean.factor * 1.03
    assert by_point.factor == pytest.approx(clean.factor, rel=0.03)
    assert by_point.count == 196
    assert group_factor(whitened=u[:8], redundancy=r[:8]) is None  # fewer than 10


def test_control_point_test_is_the_leave_one_out_of_a_gaussian() -> None:
    """Plain arrays: a point intersected by the block as X_(j) ~ N(X, Q_(j)) and given as
    l ~ N(X, S); combined by weighted least squares. The test recovers X_(j) and Q_(j)
    exactly, and T follows chi-square(3): its mean is 3 and it exceeds the 0.01 quantile in
    1 % of the cases."""
    rng = np.random.default_rng(3)
    n = 2000
    L = rng.normal(size=(n, 3, 3)) * 0.05
    Qj = L @ L.transpose(0, 2, 1) + np.eye(3) * 1e-3
    sig = np.array([0.02, 0.02, 0.03])
    truth = rng.normal(size=(n, 3)) * 100
    Xj = truth + np.einsum("nij,nj->ni", np.linalg.cholesky(Qj), rng.normal(size=(n, 3)))
    given = truth + rng.normal(size=(n, 3)) * sig
    P = np.diag(1 / sig**2)
    Qx = np.linalg.inv(np.linalg.inv(Qj) + P)
    X = np.einsum("nij,nj->ni", Qx, np.einsum("nij,nj->ni", np.linalg.inv(Qj), Xj) + given @ P)
    tests = control_point_tests(
        given_xyz=given,
        sigma_m=np.broadcast_to(sig, (n, 3)),
        adjusted_xyz=X,
        cofactor=Qx,
        alpha=0.01,
        n_tests=1,
    )
    assert_allclose(np.array([t.intersected for t in tests]), Xj, atol=1e-8)
    T = np.array([t.statistic for t in tests])
    assert T.mean() == pytest.approx(3.0, rel=0.05)
    assert np.mean([t.failed for t in tests]) == pytest.approx(0.01, abs=0.006)
    # A planimetric point (no Z given): two degrees of freedom.
    xy = control_point_tests(
        given_xyz=given[:1],
        sigma_m=[[0.02, 0.02, np.inf]],
        adjusted_xyz=X[:1],
        cofactor=Qj[:1],
        alpha=0.01,
    )[0]
    assert xy.dof == 2
    assert np.isnan(xy.difference[2])
    # Rays that do not determine the point (singular Q_(j)): not testable.
    flat = control_point_tests(
        given_xyz=given[:1], sigma_m=[sig], adjusted_xyz=X[:1], cofactor=np.diag(sig**2)[None]
    )[0]
    assert not flat.testable
    assert not flat.failed


# ----------------------------------------------------------------------------------------------
# Bundle blocks.


def _control_points(p: BundleProblem) -> np.ndarray:
    return np.flatnonzero(p.point_role == PointRole.CONTROL)


def test_linearised_test_equals_the_adjustment_without_the_point() -> None:
    """The point's intersection from the block without its coordinates, from one adjustment
    that used them, against adjusting the block again with the point as a tie point: equal
    to 2 % of its standard deviation, its covariance to 2 %."""
    block = simulate_block(rng_seed=4, strips=2, images_per_strip=4, control_sigma_m=0.01)
    p = block.problem
    opts = AdjustmentOptions(blunder_detection=False)
    res = adjust(p, opts)
    ctrl = _control_points(p)
    assert res.covariance_points is not None
    tests = control_point_tests(
        given_xyz=p.control_xyz[ctrl],
        sigma_m=p.control_sigma_m[ctrl],
        adjusted_xyz=res.points[ctrl],
        cofactor=res.covariance_points[ctrl] / res.sigma0**2,
        points=ctrl,
    )
    for t in tests[:3]:
        role = np.array(p.point_role)
        role[t.point] = PointRole.TIE
        csig = np.array(p.control_sigma_m)
        csig[t.point] = np.inf
        loo = adjust(dataclasses.replace(p, point_role=role, control_sigma_m=csig), opts)
        assert loo.covariance_points is not None
        Q = loo.covariance_points[t.point] / loo.sigma0**2
        sd = np.sqrt(np.diag(Q))
        assert np.all(np.abs(t.intersected - loo.points[t.point]) < 0.02 * sd)
        d = np.sqrt(np.diag(np.diag(p.control_sigma_m[t.point] ** 2) + Q))
        assert_allclose(t.sigma_difference, d, rtol=0.02)


def _eo_errors(result: BundleResult, block: SyntheticBlock) -> tuple[np.ndarray, np.ndarray]:
    d_ang = np.angle(np.exp(1j * (result.angles - block.true_angles)))
    return result.position - block.true_position, d_ang


@pytest.mark.parametrize("offsets", [(2.0, 3.0, 5.0)])
def test_wrong_control_point_is_named_and_the_block_as_good_as_without_it(
    offsets: tuple[float, ...],
) -> None:
    """A 3 x 5 film block with 10 control points of 1 cm sigma: one of them moved 2, 3 or 5
    GSD in easting (the issue's case; a different point per seed and offset). It is named and
    only its easting is left out (it fails on its own; northing and height pass and stay
    control), and the RMS of the centre and angle errors against the truth over all cases is
    within 1.3 times that of the same blocks without the error (measured: 1.02 and 1.02;
    1.09 and 1.08 when the whole point became a tie point); no point of the clean blocks is
    touched. The same offset in all three components turns the whole point into a tie
    point."""
    err: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"clean": [], "wrong": []}
    for seed in (0, 1, 2):
        block = simulate_block(
            rng_seed=seed,
            strips=3,
            images_per_strip=5,
            control_spacing_bases=2.0,
            control_sigma_m=0.01,
        )
        p = block.problem
        clean = adjust_with_variance_components(p)
        assert clean.demoted == ()
        ctrl = _control_points(p)
        assert ctrl.size == 10
        rng = np.random.default_rng(seed)
        for off in offsets:
            j = int(rng.choice(ctrl))
            xyz = np.array(p.control_xyz)
            xyz[j, 0] += off * block.gsd_m
            out = adjust_with_variance_components(dataclasses.replace(p, control_xyz=xyz))
            name = p.point_names[j]
            assert out.demoted == (), (seed, off, out.demoted)
            assert dict(out.partial_control) == {name: "X"}, (seed, off, out.partial_control)
            assert out.problem.point_role[j] == PointRole.CONTROL
            assert np.isinf(out.problem.control_sigma_m[j, 0])
            assert np.isfinite(out.problem.control_sigma_m[j, 1:]).all()
            assert any(
                f"'{name}'" in w and "X left out" in w and "YZ kept" in w for w in out.warnings
            ), out.warnings
            err["clean"].append(_eo_errors(clean.result, block))
            err["wrong"].append(_eo_errors(out.result, block))
            if off == offsets[-1]:  # off in every component: the whole point goes
                xyz3 = np.array(p.control_xyz)
                xyz3[j] += off * block.gsd_m
                out3 = adjust_with_variance_components(dataclasses.replace(p, control_xyz=xyz3))
                assert out3.demoted == (name,), (seed, out3.demoted, out3.partial_control)
                assert not out3.partial_control
                assert out3.problem.point_role[j] == PointRole.TIE
                assert any(f"'{name}'" in w and "tie point" in w for w in out3.warnings)
    rms = {
        k: [float(np.sqrt(np.mean(np.concatenate([e[i] for e in v]) ** 2))) for i in (0, 1)]
        for k, v in err.items()
    }
    print(
        f"wrong / clean: centres {rms['wrong'][0] / rms['clean'][0]:.3f}, angles "
        f"{rms['wrong'][1] / rms['clean'][1]:.3f}"
    )
    assert rms["wrong"][0] < 1.3 * rms["clean"][0], rms
    assert rms["wrong"][1] < 1.3 * rms["clean"][1], rms


def _stated_wrong(seed: int, camera: str) -> tuple[SyntheticBlock, BundleProblem]:
    """Tie measurements good to 0.15 px and control measurements to 0.2 px, both stated as
    0.5 px (the stage's start value and the default sigma_px)."""
    if camera == "film":
        kw: dict[str, object] = dict(strips=2, images_per_strip=4, pixel_mm=0.012)
    else:
        kw = dict(
            strips=2,
            images_per_strip=5,
            focal_mm=50.0,
            format_mm=(24.0, 36.0),
            pixel_mm=0.006,
            flying_height_m=1000.0,
            tilt_sigma_deg=0.5,
        )
    pix = float(kw["pixel_mm"])  # type: ignore[arg-type]
    block = simulate_block(rng_seed=seed, image_sigma_mm=0.15 * pix, **kw)  # type: ignore[arg-type]
    p = block.problem
    cm = p.point_role[p.obs_point] != PointRole.TIE
    rng = np.random.default_rng(1000 + seed)
    obs = np.array(p.obs_mm)
    obs[cm] = block.true_image_mm[cm] + rng.normal(0.0, 0.2 * pix, (int(cm.sum()), 2))
    return block, dataclasses.replace(
        p, obs_mm=obs, obs_sigma_mm=np.full((p.n_observations, 2), 0.5 * pix)
    )


@pytest.mark.parametrize("camera", ["film", "digital"])
def test_reported_exterior_orientation_sigmas_are_honest(camera: str) -> None:
    """RMS of (error / reported sigma) over the images of 6 seeded blocks, per element group
    (centres, angles), within 0.7-1.4 with every group's sigma estimated (measured: film
    1.08 / 0.99, digital 1.18 / 1.06); with the control measurements fixed at their stated
    0.5 px the sigmas are too large (film 0.60 / 0.63, the issue's 0.35-0.6)."""
    z, z_fixed = [], []
    for seed in range(6):
        block, p = _stated_wrong(seed, camera)
        for fixed, acc in (((), z), (("control_measurements",), z_fixed)):
            if fixed and seed >= 3:
                continue
            res = adjust_with_variance_components(p, fixed_groups=fixed).result
            assert res.covariance_exterior is not None
            sd = np.sqrt(np.diagonal(res.covariance_exterior, axis1=1, axis2=2))
            acc.append(np.column_stack(_eo_errors(res, block)) / sd)
    zz = np.concatenate(z)
    for cols in (slice(0, 3), slice(3, 6)):
        rms = float(np.sqrt(np.mean(zz[:, cols] ** 2)))
        assert 0.7 < rms < 1.4, (camera, cols, rms)
    if camera == "film":
        zf = np.concatenate(z_fixed)
        assert float(np.sqrt(np.mean(zf**2))) < 0.75


def test_every_group_is_estimated_and_reported() -> None:
    """GNSS positions stated 5 times too large and IMU attitudes 3 times: their factors
    come out near 1/5 and 1/3 and are applied; the control coordinates (few, precise: little
    redundancy) keep their sigma, said so."""
    block = simulate_block(
        rng_seed=9, strips=3, images_per_strip=5, gnss_sigma_m=0.05, imu_sigma_deg=0.003
    )
    p = dataclasses.replace(
        block.problem,
        gnss_sigma_m=block.problem.gnss_sigma_m * 5,
        imu_sigma_rad=block.problem.imu_sigma_rad * 3,
    )
    out = adjust_with_variance_components(p)
    rows = {c.group: c for c in out.variance.components}
    assert rows["gnss_positions"].applied
    assert rows["gnss_positions"].factor == pytest.approx(0.2, rel=0.25)
    assert rows["imu_attitudes"].applied
    assert rows["imu_attitudes"].factor == pytest.approx(1 / 3, rel=0.25)
    assert rows["tie_measurements"].factor == pytest.approx(1.0, rel=0.05)
    assert sum(c.redundancy_share for c in rows.values()) == pytest.approx(1.0)
    assert out.runs <= 8
    assert out.variance.settled
    with pytest.raises(ShapeMismatch, match="fixed_groups"):
        adjust_with_variance_components(p, fixed_groups=("ties",))


def test_film_block_of_three_strips_converges_in_every_rerun(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 10: a 3 x 5 film block at 1500 px (160 um scan pixel) was reported to end in
    "no convergence in 100 iterations" in the adjust stage. The same geometry on plain arrays
    (0.09 px noise as SIFT on sharp scans, 40 blunders of 20 sigma, points intersected from the
    perturbed start): every Levenberg-Marquardt run of the variance-component reruns and of the
    snooping rounds converges in at most 15 iterations (measured: 6-10 on seeds 0-3; the
    pipeline's own 3 x 5 block: 5-8 per run), the blunders are found (but those of
    two-ray points, which snooping cannot tell from their partner), sigma0 comes out 1."""
    import service.photogrammetry.bundle.solver as solver_module

    runs: list[tuple[int, bool]] = []
    run = solver_module._Solver.run

    def counted(self: object, st: object) -> object:
        out = run(self, st)  # type: ignore[arg-type]
        runs.append((out[2], out[3]))
        return out

    monkeypatch.setattr(solver_module._Solver, "run", counted)
    pix = 0.16
    block = simulate_block(
        rng_seed=1,
        strips=3,
        images_per_strip=5,
        pixel_mm=pix,
        image_sigma_mm=0.09 * pix,
        image_blunders=40,
        image_blunder_sigmas=20.0,
        initial_points="intersect",
    )
    out = adjust_with_variance_components(block.problem)
    assert out.runs >= 3
    assert runs
    assert all(conv for _, conv in runs)
    assert max(its for its, _ in runs) <= 15
    found = {r.observation for r in out.result.rejections if r.kind == "image"}
    # A blunder in a point of two rays cannot be told from its partner (which may go instead).
    assert len(set(block.blunder_obs.tolist()) & found) >= 0.8 * block.blunder_obs.size
    assert out.result.sigma0 == pytest.approx(1.0, abs=0.1)


# -- the tie group's factor on one adjustment (moved from tests/workers/test_adjust_stage.py)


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
