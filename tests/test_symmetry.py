"""Symmetry groups from BOP's models_info.json, and the symmetry-aware error."""

import numpy as np
import pytest
from conftest import _random_rotations_np

from effgrot_jax import rotations, symmetry

CYLINDER = {"diameter": 2.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
FLIP_X = np.diag([1.0, -1.0, -1.0])
# A plain cylinder as BOP writes it: continuous about z, and the flip that swaps its two caps.
CYLINDER_WITH_CAPS = {**CYLINDER, "symmetries_discrete": [np.pad(FLIP_X, ((0, 1), (0, 1))).reshape(-1).tolist()]}


def _about(axis, angle_deg) -> np.ndarray:
    return symmetry.axis_rotations(np.asarray(axis, float), np.deg2rad([angle_deg]))[0]


def test_group_sizes_and_identity_first():
    assert len(symmetry.symmetry_rotations({"diameter": 1.0})) == 1
    assert len(symmetry.symmetry_rotations(CYLINDER)) == 360
    group = symmetry.symmetry_rotations(CYLINDER_WITH_CAPS, step_deg=10.0)
    assert group.shape == (72, 3, 3)
    np.testing.assert_allclose(group[0], np.eye(3))
    np.testing.assert_allclose(group @ np.swapaxes(group, 1, 2), np.broadcast_to(np.eye(3), group.shape), atol=1e-12)
    assert symmetry.is_symmetric(CYLINDER) and not symmetry.is_symmetric({"diameter": 1.0})


def test_symmetric_answers_have_near_zero_error_where_the_plain_one_is_not():
    R_gt = _random_rotations_np(np.random.default_rng(0), 4)
    turns = np.stack([_about([0, 0, 1], a) for a in (37.3, 90.0, 181.0, -120.6)])
    R_pred = R_gt @ turns  # the cylinder turned about its own axis: the same image
    plain = np.asarray(rotations.geodesic_angle_deg(R_pred, R_gt))
    aware = symmetry.symmetric_error_deg(R_pred, R_gt, symmetry.symmetry_rotations(CYLINDER))
    assert plain.min() > 30.0
    assert aware.max() <= 0.5 + 1e-6  # half the 1-degree sampling step at most
    flipped = symmetry.symmetric_error_deg(R_gt @ FLIP_X, R_gt, symmetry.symmetry_rotations(CYLINDER_WITH_CAPS))
    np.testing.assert_allclose(flipped, 0.0, atol=1e-6)
    tilted = R_gt @ _about([1, 0, 0], 20.0)  # a tilt of the axis is a real error, symmetric or not
    np.testing.assert_allclose(
        symmetry.symmetric_error_deg(tilted, R_gt, symmetry.symmetry_rotations(CYLINDER)), 20.0, atol=1e-6
    )


def test_without_symmetries_the_error_is_the_plain_one():
    rng = np.random.default_rng(1)
    R_pred, R_gt = _random_rotations_np(rng, 6), _random_rotations_np(rng, 6)
    np.testing.assert_allclose(
        symmetry.symmetric_error_deg(R_pred, R_gt, np.eye(3)[None]),
        np.asarray(rotations.geodesic_angle_deg(R_pred, R_gt)),
        atol=1e-4,
    )


def test_bad_symmetries():
    with pytest.raises(ValueError, match="obj_1: symmetries_discrete\\[0\\]"):
        symmetry.symmetry_rotations({"symmetries_discrete": [[1, 0, 0]]}, name="obj_1")
    with pytest.raises(ValueError, match="axis"):
        symmetry.symmetry_rotations({"symmetries_continuous": [{"offset": [0, 0, 0]}]})
    with pytest.raises(ValueError, match="step_deg"):
        symmetry.symmetry_rotations(CYLINDER, step_deg=0.0)
    with pytest.raises(ValueError, match="R_pred"):
        symmetry.symmetric_error_deg(np.eye(3), np.eye(3), np.eye(3)[None])


def test_symmetry_aware_oracle_finds_the_reference_equivalent_under_the_symmetry():
    rng = np.random.default_rng(2)
    queries = _random_rotations_np(rng, 5)
    decoys = _random_rotations_np(rng, 20)
    turned = queries @ _about([0, 0, 1], 123.0)  # each query's twin under the cylinder's symmetry
    refs = np.concatenate([decoys, turned])
    picked = symmetry.nearest_reference(refs, queries, symmetry.symmetry_rotations(CYLINDER))
    np.testing.assert_allclose(picked, turned, atol=1e-6)
    plain = symmetry.nearest_reference(refs, queries, np.eye(3)[None])
    assert not np.allclose(plain, turned, atol=1e-3)  # without the symmetry a decoy is nearer


def test_canonical_rotations_pick_the_equivalent_nearest_the_identity():
    quarter_turns = np.stack([_about([0, 0, 1], a) for a in (0, 90, 180, 270)])
    R = _random_rotations_np(np.random.default_rng(3), 40)
    canonical = symmetry.canonical_rotations(R, quarter_turns)
    assert canonical.shape == (40, 3, 3) and canonical.dtype == np.float32
    np.testing.assert_allclose(symmetry.symmetric_error_deg(canonical, R, quarter_turns), 0.0, atol=1e-2)
    to_identity = lambda M: symmetry.symmetric_error_deg(M, np.broadcast_to(np.eye(3), M.shape), np.eye(3)[None])  # noqa: E731
    every_equivalent = np.stack([to_identity(R @ S) for S in quarter_turns], axis=1)
    np.testing.assert_allclose(to_identity(canonical), every_equivalent.min(axis=1), atol=1e-3)
    np.testing.assert_allclose(symmetry.canonical_rotations(canonical, quarter_turns), canonical, atol=1e-6)
    np.testing.assert_allclose(symmetry.canonical_rotations(R, np.eye(3)[None]), R, atol=1e-6)
    with pytest.raises(ValueError, match="symmetries"):
        symmetry.canonical_rotations(R, np.eye(3))
