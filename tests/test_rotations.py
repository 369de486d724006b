"""Rotation math: Gram-Schmidt, 6D, geodesic angles, FPS, in-plane rotation, validation."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effgrot_jax import rotations


def _axis_angle(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return (np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K).astype(np.float32)


def test_gram_schmidt_gives_rotations():
    x = jax.random.normal(jax.random.key(0), (100, 6))
    R = rotations.rot6d_to_matrix(x)
    chex.assert_shape(R, (100, 3, 3))
    eye = jnp.broadcast_to(jnp.eye(3), R.shape)
    chex.assert_trees_all_close(jnp.swapaxes(R, -1, -2) @ R, eye, atol=1e-5)
    chex.assert_trees_all_close(jnp.linalg.det(R), jnp.ones(100), atol=1e-5)
    # The first column is the normalised first 3D vector.
    a1 = x[:, :3] / jnp.linalg.norm(x[:, :3], axis=-1, keepdims=True)
    chex.assert_trees_all_close(R[:, :, 0], a1, atol=1e-6)


def test_6d_round_trip():
    R = rotations.random_rotations(jax.random.key(1), (50,))
    six = rotations.matrix_to_rot6d(R)
    chex.assert_shape(six, (50, 6))
    chex.assert_trees_all_close(six[:, :3], R[:, :, 0])
    chex.assert_trees_all_close(six[:, 3:], R[:, :, 1])
    chex.assert_trees_all_close(rotations.rot6d_to_matrix(six), R, atol=1e-5)
    # Scaling the columns does not change the rotation.
    scaled = jnp.concatenate([3.0 * six[:, :3], 0.5 * six[:, 3:]], -1)
    chex.assert_trees_all_close(rotations.rot6d_to_matrix(scaled), R, atol=1e-5)


def test_geodesic_angles_of_known_rotations():
    eye = np.eye(3, dtype=np.float32)
    cases = [
        (_axis_angle([0, 0, 1], np.pi / 2), np.pi / 2),
        (_axis_angle([1, 0, 0], np.pi), np.pi),
        (_axis_angle([1, 1, 1], np.deg2rad(30.0)), np.deg2rad(30.0)),
        (eye, 0.0),
    ]
    for R, expected in cases:
        np.testing.assert_allclose(float(rotations.geodesic_angle(eye, R)), expected, atol=1e-4)
    np.testing.assert_allclose(float(rotations.geodesic_angle_deg(eye, cases[0][0])), 90.0, atol=1e-3)
    # Symmetric and invariant to a common left rotation.
    A, B = rotations.random_rotations(jax.random.key(2), (2, 20))
    C = rotations.random_rotations(jax.random.key(3), (20,))
    chex.assert_trees_all_close(rotations.geodesic_angle(A, B), rotations.geodesic_angle(B, A), atol=1e-5)
    chex.assert_trees_all_close(rotations.geodesic_angle(C @ A, C @ B), rotations.geodesic_angle(A, B), atol=1e-4)


def test_degenerate_6d_is_finite_with_finite_grads():
    degenerate = jnp.array([[0.0] * 6, [1.0, 0, 0, 2.0, 0, 0], [0, 1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0, -3.0]])
    R = rotations.rot6d_to_matrix(degenerate)
    assert np.all(np.isfinite(R))
    chex.assert_trees_all_close(jnp.swapaxes(R, -1, -2) @ R, jnp.broadcast_to(jnp.eye(3), R.shape), atol=1e-5)
    chex.assert_trees_all_close(jnp.linalg.det(R), jnp.ones(4), atol=1e-5)
    target = rotations.random_rotations(jax.random.key(4), (4,))
    grads = jax.grad(lambda x: jnp.sum((rotations.rot6d_to_matrix(x) - target) ** 2))(degenerate)
    assert np.all(np.isfinite(grads))
    angle_grads = jax.grad(lambda x: jnp.sum(rotations.geodesic_angle(rotations.rot6d_to_matrix(x), target)))(
        degenerate
    )
    assert np.all(np.isfinite(angle_grads))


def _min_pairwise_angle(R):
    d = rotations.pairwise_angles_np(R, R)
    return d[~np.eye(len(R), dtype=bool)].min()


def test_farthest_point_sampling_spreads_points():
    R = np.asarray(rotations.random_rotations(jax.random.key(5), (400,)))
    idx = rotations.farthest_point_sampling(R, 16)
    assert idx.shape == (16,) and idx[0] == 0 and len(set(idx.tolist())) == 16
    np.testing.assert_array_equal(idx, rotations.farthest_point_sampling(R, 16))  # deterministic
    assert rotations.farthest_point_sampling(R, 4, start=7)[0] == 7
    fps_spread = _min_pairwise_angle(R[idx])
    rng = np.random.default_rng(0)
    random_spreads = [_min_pairwise_angle(R[rng.choice(400, 16, replace=False)]) for _ in range(30)]
    assert fps_spread > max(random_spreads), (fps_spread, max(random_spreads))
    with pytest.raises(ValueError, match="k=0"):
        rotations.farthest_point_sampling(R, 0)
    with pytest.raises(ValueError, match="k=401"):
        rotations.farthest_point_sampling(R, 401)


def test_inplane_rotation():
    a = np.deg2rad(30.0)
    Rz = rotations.inplane_rotation(a)
    chex.assert_trees_all_close(Rz @ jnp.array([1.0, 0, 0]), jnp.array([np.cos(a), np.sin(a), 0.0]), atol=1e-6)
    chex.assert_trees_all_close(Rz @ jnp.array([0, 0, 1.0]), jnp.array([0, 0, 1.0]), atol=1e-6)
    chex.assert_trees_all_close(
        rotations.inplane_rotation(0.2) @ rotations.inplane_rotation(0.5), rotations.inplane_rotation(0.7), atol=1e-6
    )
    R = rotations.random_rotations(jax.random.key(6), (10,))
    angles = jnp.linspace(-1.0, 1.0, 10)
    rolled = rotations.inplane_rotation(angles) @ R
    chex.assert_trees_all_close(rotations.geodesic_angle(R, rolled), jnp.abs(angles), atol=1e-4)


def test_check_rotations():
    R = np.asarray(rotations.random_rotations(jax.random.key(7), (5,)), np.float64)
    out = rotations.check_rotations(R, "R")
    assert out.dtype == np.float32 and out.shape == (5, 3, 3)
    with pytest.raises(ValueError, match=r"`R` must have shape"):
        rotations.check_rotations(np.zeros((5, 3)), "R")
    with pytest.raises(ValueError, match="floating point"):
        rotations.check_rotations(np.eye(3, dtype=np.int32)[None], "R")
    bad = R.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        rotations.check_rotations(bad, "R")
    with pytest.raises(ValueError, match="not rotations"):
        rotations.check_rotations(R * 1.01, "R")
    with pytest.raises(ValueError, match="reflections"):
        rotations.check_rotations(-R, "R")


def test_random_rotations_are_uniform_rotations():
    R = rotations.random_rotations(jax.random.key(8), (4000,))
    chex.assert_trees_all_close(jnp.linalg.det(R), jnp.ones(4000), atol=1e-4)
    # Haar measure: E[R] = 0 (each entry has variance 1/3, so the mean of 4000 is within ~0.03).
    assert float(jnp.abs(R.mean(0)).max()) < 0.05
    assert rotations.accuracy_at(np.array([1.0, 5.0, 20.0, 30.0]), 15.0) == 50.0
