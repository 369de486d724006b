import chex
import jax
import numpy as np

from effgrot_jax import baselines, rotations


def test_oracle_picks_the_reference_nearest_in_rotation():
    refs = np.asarray(rotations.random_rotations(jax.random.key(0), (12,)))
    # Each query is a reference rotated by a small angle, so its nearest reference is known.
    expected = np.array([3, 7, 0, 11, 7])
    small = np.asarray(rotations.inplane_rotation(np.full(5, np.deg2rad(2.0))))
    queries = small @ refs[expected]
    copied, idx = baselines.nearest_reference_oracle(refs, queries)
    np.testing.assert_array_equal(np.asarray(idx), expected)
    chex.assert_trees_all_close(np.asarray(copied), refs[expected])


def test_oracle_error_is_never_worse_than_any_reference():
    refs = np.asarray(rotations.random_rotations(jax.random.key(1), (8,)))
    queries = np.asarray(rotations.random_rotations(jax.random.key(2), (20,)))
    copied, _ = baselines.nearest_reference_oracle(refs, queries)
    best = np.rad2deg(rotations.pairwise_angles_np(queries, refs)).min(axis=1)
    np.testing.assert_allclose(np.asarray(rotations.geodesic_angle_deg(copied, queries)), best, atol=1e-2)


def test_latent_nn_copies_the_rotation_of_the_matching_latent():
    rng = np.random.default_rng(0)
    ref_latents = rng.normal(size=(6, 2, 2, 4)).astype(np.float32)
    refs = np.asarray(rotations.random_rotations(jax.random.key(3), (6,)))
    expected = np.array([5, 2, 2, 0])
    queries = ref_latents[expected] + 0.01 * rng.normal(size=(4, 2, 2, 4)).astype(np.float32)
    copied, idx = baselines.latent_nearest_neighbour(ref_latents, refs, queries)
    np.testing.assert_array_equal(np.asarray(idx), expected)
    chex.assert_trees_all_close(np.asarray(copied), refs[expected])


def test_latent_nn_distance_is_measured_on_standardised_latents():
    # Channel 0 has a huge scale but no information; after standardisation channel 1 decides.
    ref_latents = np.array([[[[100.0, 0.0]]], [[[0.0, 1.0]]]], np.float32)  # (2, 1, 1, 2)
    query = np.array([[[[90.0, 1.0]]]], np.float32)
    refs = np.asarray(rotations.random_rotations(jax.random.key(4), (2,)))
    _, raw_idx = baselines.latent_nearest_neighbour(ref_latents, refs, query)
    _, std_idx = baselines.latent_nearest_neighbour(
        ref_latents, refs, query, mean=np.zeros(2), std=np.array([1e4, 1.0])
    )
    assert int(raw_idx[0]) == 0
    assert int(std_idx[0]) == 1
