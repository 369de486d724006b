"""The on-disk latent cache: keyed by encoder/crop/backgrounds, resumable, never mixed across encoders."""

import json

import chex
import numpy as np
import pytest
from conftest import make_stub_encoder

from effgrot_jax import latent_cache
from effgrot_jax.datasets import renders


@pytest.fixture
def dataset(make_renders):
    path = make_renders(splits={"train": 3, "val": 1}, num_views=6, size=32)
    return path, renders.open_renders(path)


def _build(dataset, encoder=None, **kwargs):
    path, ds = dataset
    names = ds.object_names()
    kwargs = dict(dict(crop_size=16, backgrounds="none", variants=1, batch_size=8, progress=False), **kwargs)
    directory = latent_cache.build(ds, path, encoder or make_stub_encoder(), names, **kwargs)
    return directory, names


def test_build_then_load(dataset):
    directory, names = _build(dataset)
    assert directory.parent == dataset[0] / "latents"
    assert directory.name == "stub-1-16-none"
    data = latent_cache.load(directory, names)
    chex.assert_shape(data.latents, [(6, 1, 2, 2, 4)] * len(names))
    assert data.latents[0].dtype == np.float16
    np.testing.assert_allclose(data.rotations[0], dataset[1].load(names[0]).rotations, atol=1e-6)
    info = json.loads((directory / "cache.json").read_text())
    assert info["encoder_fingerprint"] == "stub-1" and info["crop_size"] == 16


def test_second_build_reuses_and_resumes_after_a_kill(dataset):
    directory, names = _build(dataset)
    before = {n: (directory / f"{n}.npz").stat().st_mtime_ns for n in names}
    original = latent_cache.load(directory, names)
    # A run killed mid-way: one object never written, a stray temporary file left behind.
    (directory / f"{names[1]}.npz").unlink()
    (directory / f".{names[1]}.npz.tmp999").write_bytes(b"partial")
    _build(dataset)
    after = {n: (directory / f"{n}.npz").stat().st_mtime_ns for n in names}
    assert [n for n in names if after[n] != before.get(n)] == [names[1]]
    np.testing.assert_array_equal(latent_cache.load(directory, names).latents[1], original.latents[1])


def test_changed_renders_are_reencoded(dataset):
    directory, names = _build(dataset)
    cameras = dataset[0] / "objects" / names[0] / "cameras.npz"
    with np.load(cameras) as stored:
        arrays = dict(stored)
    arrays["t"] = arrays["t"] + 1.0
    np.savez(cameras, **arrays)
    before = (directory / f"{names[2]}.npz").stat().st_mtime_ns, (directory / f"{names[0]}.npz").stat().st_mtime_ns
    _build(dataset)
    assert (directory / f"{names[2]}.npz").stat().st_mtime_ns == before[0]
    assert (directory / f"{names[0]}.npz").stat().st_mtime_ns != before[1]


def test_other_encoder_gets_its_own_folder_and_never_reads_another(dataset):
    first, _ = _build(dataset)
    second, _ = _build(dataset, make_stub_encoder("stub-2"))
    assert first != second
    # A folder whose name says "stub-3" but whose latents came from stub-1 is refused.
    (first.parent / "stub-3-16-none").mkdir()
    (first / "cache.json").rename(first.parent / "stub-3-16-none" / "cache.json")
    with pytest.raises(ValueError, match="computed with encoder .*stub-1.*not with the configured encoder"):
        _build(dataset, make_stub_encoder("stub-3"))


def test_backgrounds_give_distinct_deterministic_variants(dataset, make_renders):
    directory, names = _build(dataset, backgrounds="builtin", variants=2)
    assert directory.name == "stub-1-16-builtin2"
    latents = latent_cache.load(directory, names).latents[0]
    chex.assert_shape(latents, (6, 2, 2, 2, 4))
    assert np.abs(latents[:, 0].astype(np.float32) - latents[:, 1]).max() > 1e-3
    copy = make_renders(splits={"train": 3, "val": 1}, num_views=6, size=32)
    again, _ = _build((copy, renders.open_renders(copy)), backgrounds="builtin", variants=2)
    np.testing.assert_array_equal(latent_cache.load(again, names).latents[0], latents)


def test_prepare_views_composites_only_outside_the_mask():
    rng = np.random.default_rng(0)
    images = np.full((2, 16, 16, 3), 200, np.uint8)
    masks = np.zeros((2, 16, 16), bool)
    masks[:, 4:12, 4:12] = True
    out = latent_cache.prepare_views(images, masks, 16, latent_cache.background_source("builtin"), 3, rng)
    chex.assert_shape(out, (2, 3, 16, 16, 3))
    np.testing.assert_allclose(out[:, :, 4:12, 4:12], 200 / 255, atol=1e-6)
    assert np.abs(out[:, :, :4] - 200 / 255).max() > 0.05


def test_latent_stats_per_channel():
    rng = np.random.default_rng(1)
    latents = [rng.normal(loc=[1.0, -2.0], scale=[0.5, 3.0], size=(50, 2, 3, 3, 2)) for _ in range(3)]
    stats = latent_cache.latent_stats(latents)
    flat = np.concatenate([x.reshape(-1, 2) for x in latents])
    np.testing.assert_allclose(stats["mean"], flat.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["std"], flat.std(0), rtol=1e-5)


def test_bad_background_setting():
    with pytest.raises(ValueError, match="config.data.backgrounds"):
        latent_cache.background_source("/no/such/folder")


def test_grey_objects_are_drawn_per_object_and_keep_their_own_folder(dataset):
    images = np.random.default_rng(0).integers(0, 256, (6, 8, 8, 3), dtype=np.uint8)
    names = [f"obj{i:03d}" for i in range(200)]
    greyed = [not np.array_equal(latent_cache.object_colours(images, n, 0.3), images) for n in names]
    assert 40 <= sum(greyed) <= 80  # about 30% of the objects
    grey = latent_cache.object_colours(images, names[greyed.index(True)], 0.3)
    assert np.all(grey[..., 0] == grey[..., 1]) and np.all(grey[..., 1] == grey[..., 2])  # every view grey
    np.testing.assert_array_equal(latent_cache.object_colours(images, names[greyed.index(True)], 0.3), grey)
    assert latent_cache.object_colours(images, names[0], 0.0) is images
    plain, _ = _build(dataset)
    all_grey, object_names = _build(dataset, grey_object_prob=1.0)
    assert all_grey.name == plain.name + "-g1"
    grey_latents, plain_latents = (latent_cache.load(d, object_names).latents[0] for d in (all_grey, plain))
    assert np.abs(grey_latents.astype(np.float32) - plain_latents).max() > 1e-3
    with pytest.raises(ValueError, match="grey_object_prob"):
        _build(dataset, grey_object_prob=1.5)
