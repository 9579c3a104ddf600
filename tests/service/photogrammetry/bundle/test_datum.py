"""The datum and geometry checks (service.photogrammetry.bundle.datum): the similarity
directions of a free network and how many of them control fixes, and through the adjustment
free networks, GNSS datums, control on a line, weak images and blocks in parts."""

from __future__ import annotations

import numpy as np
import pytest

from service.photogrammetry.bundle.datum import datum_rank, nullspace
from service.photogrammetry.bundle.linearize import State
from service.photogrammetry.bundle.problem import PointRole
from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.photogrammetry.errors import DegenerateConfiguration, TooFewPoints
from service.photogrammetry.rotation import rotation_matrix
from service.photogrammetry.similarity3d import fit_similarity3d
from service.synthetic.simulate import SyntheticBlock, simulate_block
from tests.service.photogrammetry.bundle.blocks import subset, with_changes

NO_SNOOP = AdjustmentOptions(blunder_detection=False)

XYZ = np.array([1.0, 1.0, 1.0])
XY = np.array([1.0, 1.0, np.inf])
Z = np.array([np.inf, np.inf, 1.0])


@pytest.mark.parametrize(
    ("points", "rank"),
    [
        ([], 0),
        ([((0, 0, 0), XYZ), ((100, 0, 5), XYZ), ((0, 100, 10), XYZ)], 7),
        # On a line: the rotation about it is free.
        ([((0, 0, 0), XYZ), ((100, 0, 0), XYZ), ((200, 0, 0), XYZ)], 6),
        ([((0, 0, 0), XYZ), ((100, 50, 0), XYZ)], 6),
        # The classical minimum: two planimetric and three height points not on a line.
        (
            [
                ((0, 0, 0), XY),
                ((100, 0, 0), XY),
                ((0, 0, 1), Z),
                ((100, 0, 2), Z),
                ((0, 100, 3), Z),
            ],
            7,
        ),
        # Heights on a line leave the tilt about it free.
        ([((0, 0, 0), XY), ((100, 0, 0), XY), ((0, 0, 1), Z), ((100, 0, 2), Z)], 6),
        # Heights alone fix the vertical shift and the two tilts.
        ([((0, 0, 1), Z), ((100, 0, 2), Z), ((0, 100, 3), Z)], 3),
    ],
)
def test_datum_rank_counts_the_similarity_parameters_control_fixes(
    points: list[tuple[tuple[float, float, float], np.ndarray]], rank: int
) -> None:
    """The rank of the linearised spatial similarity's rows of the given components."""
    assert datum_rank([(np.array(p, dtype=float), s) for p, s in points]) == rank


def test_nullspace_directions_are_a_similarity_of_the_exterior_orientation() -> None:
    """Each of the 7 directions moves the centres by a shift, a small rotation about their
    centroid or a scale, and turns every image's rotation by ``dR = [e]x R`` (a rotation) or
    not at all (shift, scale); the datum constraints G scale the angle rows by the centres'
    mean distance from their centroid."""
    rng = np.random.default_rng(0)
    k = 5
    C = rng.normal(0, 300, (k, 3)) + [1000, 2000, 1500]
    ang = rng.normal(0, 0.1, (k, 3))
    st = State(C=C, ang=ang, X=np.zeros((1, 3)), cal=np.zeros((1, 8)))
    G, H = nullspace(st)
    assert G.shape == H.shape == (6 * k, 7)
    Hk, Gk = H.reshape(k, 6, 7), G.reshape(k, 6, 7)
    Cc = C - C.mean(axis=0)
    R = rotation_matrix(ang[:, 0], ang[:, 1], ang[:, 2])
    eps = 1e-6
    for a in range(7):
        e = np.zeros(3)
        if a < 3:
            e[a] = 1.0
            move, turn = np.broadcast_to(e, (k, 3)), np.zeros((3, 3))
        elif a < 6:
            e[a - 3] = 1.0
            move = np.cross(e, Cc)
            turn = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
        else:
            move, turn = Cc, np.zeros((3, 3))
        np.testing.assert_allclose(Hk[:, :3, a], move, atol=1e-9)
        da = Hk[:, 3:, a]
        dR = (rotation_matrix(*(ang + eps * da).T) - R) / eps
        np.testing.assert_allclose(dR, turn @ R, atol=1e-5)
    scale = np.sqrt((Cc**2).sum(axis=1).mean())
    np.testing.assert_allclose(Gk[:, :3], Hk[:, :3])
    np.testing.assert_allclose(Gk[:, 3:], scale * Hk[:, 3:])


def test_free_network_uses_inner_constraints_and_says_so() -> None:
    block = simulate_block(rng_seed=3, strips=2, images_per_strip=4, control="none")
    r = adjust(block.problem, NO_SNOOP)
    assert r.datum == "inner constraints"
    assert any("free network" in w for w in r.warnings)
    # Up to a similarity the free network is the truth.
    fit = fit_similarity3d(source=r.position, target=block.true_position)
    assert np.sqrt(np.mean(fit.residuals**2)) < 0.5
    # The redundancy counts the 7-parameter datum defect.
    p = block.problem
    n_eq = 2 * p.n_observations
    assert r.redundancy == n_eq - (6 * p.n_images + 3 * p.n_points) + 7
    assert 0.9 < r.sigma0 < 1.1


def test_gnss_alone_fixes_the_datum() -> None:
    block = simulate_block(
        rng_seed=4, strips=2, images_per_strip=4, control="none", gnss_sigma_m=0.05
    )
    r = adjust(block.problem, NO_SNOOP)
    assert r.datum == "gnss"
    err = np.linalg.norm(r.position - block.true_position, axis=1)
    assert np.median(err) < 0.2


def test_control_on_a_line_is_degenerate() -> None:
    block = simulate_block(rng_seed=2, strips=1, images_per_strip=5, control=3)
    p = block.problem
    ctrl = np.flatnonzero(p.point_role == PointRole.CONTROL)
    # Move the given coordinates of all control points onto one line (along X).
    given = p.control_xyz.copy()
    t = np.linspace(0, 1, ctrl.size)
    given[ctrl] = given[ctrl[0]] + t[:, None] * (given[ctrl[-1]] - given[ctrl[0]])
    bad = with_changes(p, control_xyz=given)
    with pytest.raises(DegenerateConfiguration, match="datum"):
        adjust(bad, NO_SNOOP)


def test_image_with_too_few_observations_is_named() -> None:
    p = simulate_block(rng_seed=6, strips=1, images_per_strip=4, control=6).problem
    keep = np.flatnonzero(p.obs_image != 3)
    keep = np.concatenate([keep, np.flatnonzero(p.obs_image == 3)[:2]])
    bad = subset(p, keep)
    with pytest.raises(TooFewPoints, match=f"'{p.image_names[3]}' \\(2\\)"):
        adjust(bad, NO_SNOOP)


def split_block(seed: int) -> tuple[SyntheticBlock, object, np.ndarray]:
    """A 1 x 6 strip with every observation linking images 0-2 with images 3-5 dropped
    (the shared tie points wholly, the shared control points' in the right half), 8 random
    control points; returns the block, the split problem
    and the control points that the right half still observes."""
    block = simulate_block(rng_seed=seed, strips=1, images_per_strip=6, control=8)
    p = block.problem
    left = np.isin(p.obs_image, [0, 1, 2])
    shared = np.intersect1d(np.unique(p.obs_point[left]), np.unique(p.obs_point[~left]))
    tie = p.point_role[p.obs_point] == PointRole.TIE
    drop = np.isin(p.obs_point, shared) & (~left | tie)
    split = subset(p, np.flatnonzero(~drop))
    ctrl = np.flatnonzero(p.point_role == PointRole.CONTROL)
    right = np.intersect1d(ctrl, split.obs_point[~np.isin(split.obs_image, [0, 1, 2])])
    return block, split, right


def test_two_blocks_without_common_points_are_named() -> None:
    """A part without control of its own is refused and named with its datum defect."""
    _block, split, right = split_block(8)
    assert right.size >= 1
    # The right half's control becomes tie points: it has no datum of its own.
    role = split.point_role.copy()
    role[right] = PointRole.TIE
    bad = with_changes(split, point_role=role)
    with pytest.raises(DegenerateConfiguration, match=r"2 parts.*fix 0 of its 7 datum"):
        adjust(bad, NO_SNOOP)


def test_parts_each_with_control_of_their_own_are_adjusted_together() -> None:
    """Two halves of a strip that share no point, each with >= 3 control points not on a
    line: one adjustment, named in the warnings, the projection centres as good as those of
    the connected strip (within 2x and 0.5 m at 1500 m flying height, 2 cm control)."""
    block, split, right = split_block(8)
    assert right.size >= 3
    r = adjust(split, NO_SNOOP)
    assert r.converged
    assert any(
        "2 parts that share no points, each fixed by its own control" in w for w in r.warnings
    )
    err = np.linalg.norm(r.position - block.true_position, axis=1)
    full = adjust(block.problem, NO_SNOOP)
    err_full = np.linalg.norm(full.position - block.true_position, axis=1)
    assert err.max() < max(2 * err_full.max(), 0.5), (err, err_full)
    assert 0.8 < r.sigma0 < 1.25
    # Two control points left in the right half: 7 parameters not fixed there, refused.
    role = split.point_role.copy()
    role[right[2:]] = PointRole.TIE
    with pytest.raises(DegenerateConfiguration, match="fix 6 of its 7 datum"):
        adjust(with_changes(split, point_role=role), NO_SNOOP)
