"""The stateless batch sampler and batch assembly from cached latents."""

import chex
import numpy as np
import pytest

from effgrot_jax import encoders, input_pipeline, latent_cache


def _cached(num_objects=6, views=20, variants=2, hwc=(2, 2, 3)):
    # Latent value encodes (object, view, variant), so the test can check which entry was taken.
    latents = [
        np.stack(
            [np.stack([np.full(hwc, o * 1000 + v * 10 + j, np.float32) for j in range(variants)]) for v in range(views)]
        ).astype(np.float32)
        for o in range(num_objects)
    ]
    rots = [np.tile(np.eye(3, dtype=np.float32), (views, 1, 1)) * (1 + o) for o in range(num_objects)]
    return latent_cache.CachedLatents([f"o{i}" for i in range(num_objects)], latents, rots)


def test_indices_are_a_pure_function_of_seed_and_step():
    args = ([20] * 6, 3, (4, 8), 5, 2)
    a, b = input_pipeline.sample_indices(7, 11, *args), input_pipeline.sample_indices(7, 11, *args)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    others = [input_pipeline.sample_indices(7, s, *args) for s in range(12, 20)]
    assert any(not np.array_equal(a.views, o.views) for o in others if o.views.shape == a.views.shape)


def test_views_drawn_without_replacement_and_objects_distinct():
    for step in range(30):
        idx = input_pipeline.sample_indices(0, step, [20] * 6, 4, (4, 8, 16), 4, 3)
        assert idx.num_refs in (4, 8, 16)
        chex.assert_shape(idx.views, (4, idx.num_refs + 4))
        assert len(set(idx.objects.tolist())) == 4
        for row in idx.views:
            assert len(set(row.tolist())) == len(row)
        assert idx.variants.min() >= 0 and idx.variants.max() < 3


def test_num_refs_choices_all_used():
    ks = {input_pipeline.sample_indices(0, s, [40] * 4, 2, (4, 8, 16), 4).num_refs for s in range(60)}
    assert ks == {4, 8, 16}


def test_latent_batches_pick_the_indexed_entries():
    data = _cached()
    batches = input_pipeline.LatentBatches(data, seed=3, batch_objects=3, num_refs=(5,), num_queries=4)
    batch = batches(2)
    idx = batches.indices(2)
    chex.assert_shape(batch["ref_latents"], (3, 5, 2, 2, 3))
    chex.assert_shape(batch["query_latents"], (3, 4, 2, 2, 3))
    chex.assert_shape(batch["ref_rotations"], (3, 5, 3, 3))
    expected = idx.objects[:, None] * 1000 + idx.views * 10 + idx.variants
    np.testing.assert_array_equal(batch["ref_latents"][..., 0, 0, 0], expected[:, :5])
    np.testing.assert_array_equal(batch["query_latents"][..., 0, 0, 0], expected[:, 5:])
    np.testing.assert_array_equal(batch["query_rotations"][:, 0, 0, 0], 1 + idx.objects)


def test_references_from_their_own_cache():
    data, references = _cached(variants=2), _cached(variants=3)
    references = references._replace(latents=[x + 0.5 for x in references.latents])  # marks the reference cache
    batches = input_pipeline.LatentBatches(data, 3, 3, (5,), 4, reference_data=references)
    for step in range(5):
        batch, idx = batches(step), batches.indices(step)
        expected = idx.objects[:, None] * 1000 + idx.views * 10 + idx.variants
        np.testing.assert_array_equal(batch["ref_latents"][..., 0, 0, 0], expected[:, :5] + 0.5)
        np.testing.assert_array_equal(batch["query_latents"][..., 0, 0, 0], expected[:, 5:])
        assert idx.variants[:, 5:].max() < 2
    assert {int(j) for step in range(20) for j in batches.indices(step).variants[:, :5].ravel()} == {0, 1, 2}
    with pytest.raises(ValueError, match="same objects and views"):
        input_pipeline.LatentBatches(data, 3, 3, (5,), 4, reference_data=_cached(views=21))


@pytest.mark.parametrize(
    "views, batch_objects, num_refs, num_queries, message",
    [
        ([20] * 6, 3, (16,), 5, "fewer views than K \\+ Q"),
        ([20] * 2, 3, (4,), 4, "only 2 objects"),
        ([], 1, (4,), 4, "no objects"),
        ([20] * 6, 3, (), 4, "num_refs"),
    ],
)
def test_check_sampling_errors(views, batch_objects, num_refs, num_queries, message):
    with pytest.raises(ValueError, match=message):
        input_pipeline.check_sampling(views, [f"o{i}" for i in range(len(views))], batch_objects, num_refs, num_queries)


def test_on_the_fly_batches_are_deterministic_with_fresh_backgrounds(make_renders, stub_encoder, monkeypatch):
    from effgrot_jax.datasets import renders

    path = make_renders(splits={"train": 3}, num_views=10, size=32)
    ds = renders.open_renders(path)
    objects = [ds.load(n) for n in ds.object_names("train")]
    encode = encoders.make_batched_encode(stub_encoder(), batch_size=16)
    batches = input_pipeline.OnTheFlyBatches(
        objects, encode, seed=0, batch_objects=2, num_refs=(3,), num_queries=2, crop_size=16, backgrounds="builtin"
    )
    first, again = batches(5), batches(5)
    chex.assert_shape(first["ref_latents"], (2, 3, 2, 2, 4))
    chex.assert_shape(first["query_rotations"], (2, 2, 3, 3))
    for key in first:
        np.testing.assert_array_equal(first[key], again[key])
    idx = input_pipeline.sample_indices(0, 5, [10] * 3, 2, (3,), 2)
    np.testing.assert_allclose(
        first["ref_rotations"][0], objects[idx.objects[0]].rotations[idx.views[0, :3]], atol=1e-6
    )
    # The same views at another step lie on other backgrounds, so their latents differ.
    monkeypatch.setattr(input_pipeline, "sample_indices", lambda *args, **kwargs: idx)
    later = batches(6)
    np.testing.assert_array_equal(later["ref_rotations"], first["ref_rotations"])
    assert np.abs(later["ref_latents"].astype(np.float32) - first["ref_latents"]).max() > 1e-3
