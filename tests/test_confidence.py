"""Confidence scores: each one on inputs whose answer is known."""

import jax
import numpy as np
import pytest

from effgrot_jax import confidence, inplane, rotations


def _about_z(deg):
    return np.asarray(rotations.inplane_rotation(np.deg2rad(np.asarray(deg, np.float32))), np.float64)


def test_nearest_reference_angle_and_gap():
    refs = _about_z([0.0, 40.0, 80.0, 120.0])  # spacing 40 degrees
    predicted = _about_z([10.0, 40.0, 200.0])
    np.testing.assert_allclose(
        confidence.nearest_reference_angle_deg(predicted, refs), [10, 0, 80], atol=0.05
    )  # arccos near 0
    assert confidence.reference_spacing_deg(refs) == pytest.approx(40.0, abs=1e-3)
    np.testing.assert_allclose(confidence.reference_gap(predicted, refs), [0.25, 0.0, 2.0], atol=2e-3)
    with pytest.raises(ValueError, match="at least 2"):
        confidence.reference_spacing_deg(refs[:1])


def test_attention_entropy_is_zero_for_one_reference_and_one_for_uniform():
    attention = np.array([[1.0, 0, 0, 0], [0.25, 0.25, 0.25, 0.25], [0.5, 0.5, 0, 0]])
    np.testing.assert_allclose(confidence.attention_entropy(attention), [0.0, 1.0, 0.5], atol=1e-9)
    with pytest.raises(ValueError, match="K >= 2"):
        confidence.attention_entropy(np.ones((3, 1)))


def _about_x(deg):
    """Rotations about the camera x axis: each one a different viewpoint."""
    z_to_x = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    return z_to_x @ _about_z(deg) @ z_to_x.T


def test_attention_spread_weighs_the_angles_to_the_viewpoints():
    refs = _about_x([0.0, 40.0, 80.0])
    attention = np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0]])
    spread = confidence.attention_spread_deg(_about_x([0.0, 20.0]), attention, refs)
    np.testing.assert_allclose(spread, [0.0, 20.0], atol=0.05)
    # Rolled copies of those references are their viewpoints: attention shared among the copies of
    # the right one, as among the rolled copies of the answer, costs nothing.
    images = np.zeros((3, 8, 8, 3), np.uint8)
    _, rolled = inplane.augment_inplane(images, refs.astype(np.float32))
    np.testing.assert_array_equal(confidence.viewpoints(rolled), np.tile(np.arange(3), 5))
    rounded = np.round(np.asarray(rotations.random_rotations(jax.random.key(3), (6,)), np.float64), 4)  # as typed in
    np.testing.assert_array_equal(confidence.viewpoints(rounded), np.arange(6))
    shared = np.zeros((2, 15))
    shared[0, 0::3] = 0.2  # the five copies of reference 0
    shared[1, [0, 1]] = 0.5
    predicted = np.stack([rolled[3], _about_x(20.0)])  # reference 0 rolled by -20 deg; between 0 and 1
    np.testing.assert_allclose(confidence.attention_spread_deg(predicted, shared, rolled), [0.0, 20.0], atol=0.05)
    per_reference = np.sum(shared * np.rad2deg(rotations.pairwise_angles_np(predicted, rolled)), axis=1)
    np.testing.assert_allclose(per_reference[0], 0.2 * (20 + 0 + 20 + 40 + 60), atol=0.05)  # what it is not


def test_inplane_disagreement_undoes_the_roll_of_rotate_inplane():
    R = np.asarray(rotations.random_rotations(jax.random.key(0), (6,)), np.float32)
    angles = (-20.0, 15.0)
    # What a perfect model predicts for the rotated copies: the rolled ground truth.
    rolled = np.stack([inplane.rotate_inplane(np.zeros((6, 8, 8, 3), np.uint8), R, a)[1] for a in angles])
    np.testing.assert_allclose(confidence.inplane_disagreement_deg(R, rolled, angles), 0.0, atol=0.05)
    # Predictions that ignore the roll disagree by the mean roll angle.
    ignoring = np.stack([R, R])
    np.testing.assert_allclose(confidence.inplane_disagreement_deg(R, ignoring, angles), 17.5, atol=0.05)
