"""Predictor (the trained-model bundle): images in, rotations out; resizing, validation, save/load."""

import collections
import json

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_gen.api import look_at_views
from effgrot_jax import baselines, inplane, model, onboard, rotations, symmetry
from effgrot_jax.predictor import Predictor, average, load_onboarded

CROP = 16
CHANNELS = 4
# A stand-in with the `effgrot_jax.encoders.Encoder` fields, so these tests do not need real weights.
FakeEncoder = collections.namedtuple("FakeEncoder", "name params apply latent_channels fingerprint")


def _pool_encoder_apply(params, images):
    """(B, H, W, 3) -> 8x8 average pool -> 1x1 conv -> (B, H/8, W/8, C)."""
    b, h, w, _ = images.shape
    pooled = images.reshape(b, h // 8, 8, w // 8, 8, 3).mean(axis=(2, 4))
    return jnp.tanh(pooled @ params["w"] + params["b"])


def _encoder(seed=0):
    key_w, key_b = jax.random.split(jax.random.key(seed))
    params = {"w": jax.random.normal(key_w, (3, CHANNELS)) * 3.0, "b": jax.random.normal(key_b, (CHANNELS,))}
    return FakeEncoder("fake", params, _pool_encoder_apply, CHANNELS, f"fake-{seed}")


def _predictor(attention="query_isolation"):
    net = model.EffGRot(embed_dim=32, depth=2, num_heads=4, attention=attention)
    variables = model.init_variables(net, jax.random.key(0), (CROP // 8, CROP // 8, CHANNELS))
    return Predictor(net, variables, _encoder(), crop_size=CROP)


def _images(n, size=24, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def onboarded():
    predictor = _predictor()
    ref_R = np.asarray(rotations.random_rotations(jax.random.key(1), (6,)))
    return predictor, predictor.onboard(_images(6), ref_R), ref_R


def test_predict_matches_model_on_resized_latents(onboarded):
    predictor, obj, ref_R = onboarded
    queries = _images(3, seed=1)
    R = predictor.predict(obj, queries)
    assert isinstance(R, np.ndarray) and R.dtype == np.float32 and R.shape == (3, 3, 3)
    rotations.check_rotations(R, "R")

    def latents(images):
        images = images.astype(np.float32) / 255.0
        resized = np.stack([cv2.resize(im, (CROP, CROP), interpolation=cv2.INTER_AREA) for im in images])
        return _pool_encoder_apply(predictor.encoder.params, resized)

    refs = model.onboard(predictor.net, predictor.variables, latents(_images(6)), ref_R)
    expected = model.predict(predictor.net, predictor.variables, refs, latents(queries))
    chex.assert_trees_all_close(R, np.asarray(expected), atol=1e-4)
    # Float input in [0, 1] gives the same as uint8.
    chex.assert_trees_all_close(predictor.predict(obj, queries.astype(np.float32) / 255.0), R, atol=1e-4)
    # Latents in, the same rotations out.
    chex.assert_trees_all_close(predictor.predict_latents(obj, predictor.encode(queries)), R, atol=1e-5)
    assert predictor.latent_shape == (CROP // 8, CROP // 8, CHANNELS) and predictor.embed_dim == 32


def test_onboarding_with_symmetries_labels_references_by_their_canonical_equivalents(onboarded):
    predictor, _, ref_R = onboarded
    about_z = symmetry.symmetry_rotations({"symmetries_continuous": [{"axis": [0, 0, 1]}]}, step_deg=90.0)
    canonical = symmetry.canonical_rotations(ref_R, about_z)
    obj = predictor.onboard(_images(6), ref_R, symmetries=about_z)
    np.testing.assert_allclose(obj.rotations, canonical, atol=1e-6)
    assert not np.allclose(canonical, ref_R, atol=1e-3)
    by_hand = predictor.onboard(_images(6), canonical)
    queries = _images(3, seed=1)
    np.testing.assert_allclose(predictor.predict(obj, queries), predictor.predict(by_hand, queries), atol=1e-5)


def test_inplane_augmented_references_are_the_rolled_views(onboarded):
    predictor, _, ref_R = onboarded
    images = _images(6, size=CROP)
    augmented = predictor.onboard(images, ref_R, inplane_aug="always")
    rolled_images, rolled_R = inplane.augment_inplane(images.astype(np.float32) / 255.0, ref_R)
    expected = predictor.onboard(rolled_images, rolled_R)
    assert augmented.rotations.shape == (6 * len(inplane.INPLANE_ANGLES_DEG), 3, 3)
    chex.assert_trees_all_close(augmented.rotations, rolled_R, atol=1e-6)
    chex.assert_trees_all_close(augmented.references.tokens, expected.references.tokens, atol=1e-5)


def test_the_inplane_policy_decides_from_the_references_and_is_saved(tmp_path):
    upright = look_at_views(np.linspace(0, 300, 6), np.full(6, 20.0))[0]
    rolled = np.stack(
        [np.asarray(rotations.inplane_rotation(a)) @ r for a, r in zip(np.linspace(-0.6, 0.6, 6), upright)]
    )
    auto = _predictor().with_inplane_aug("auto")
    images = _images(6, size=CROP)
    assert auto.onboard(images, upright).num_references == 6
    assert auto.onboard(images, rolled).num_references == 6 * len(inplane.INPLANE_ANGLES_DEG)
    assert auto.onboard(images, rolled, inplane_aug="never").num_references == 6
    views, view_rotations = auto.reference_views(images, rolled)  # what onboard makes, as images
    assert views.dtype == images.dtype and views.shape == (30, CROP, CROP, 3) and view_rotations.shape == (30, 3, 3)
    np.testing.assert_allclose(view_rotations[12:18], rolled, atol=1e-6)  # angle-major: the 0 deg roll is third
    assert auto.reference_views(images, upright)[0] is images
    auto.save(tmp_path / "auto")
    assert load_onboarded(tmp_path / "auto", encoder=_encoder())[0].inplane_aug == "auto"
    with pytest.raises(ValueError, match="policy must be one of"):
        auto.with_inplane_aug("yes")
    # An onboarded object's folder keeps one crop per reference, rolled copies included.
    folder = onboard.write_object(tmp_path / "obj", auto, images, rolled, {"format": "test"})
    written = len(list((folder / onboard.CROPS).glob("*.png")))
    stored = load_onboarded(folder, encoder=_encoder())[1].num_references
    assert written == stored == json.loads((folder / onboard.OBJECT_JSON).read_text())["num_references"] == 30


def test_attention_output(onboarded):
    predictor, obj, _ = onboarded
    R, attention = predictor.predict(obj, _images(2, size=CROP, seed=2), return_attention=True)
    assert R.shape == (2, 3, 3) and attention.shape == (2, 6)
    np.testing.assert_allclose(attention.sum(-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("attention", model.ATTENTION_MODES)
def test_save_load_round_trip(tmp_path, attention):
    predictor = _predictor(attention)
    obj = predictor.onboard(_images(5), np.asarray(rotations.random_rotations(jax.random.key(2), (5,))))
    queries = _images(4, seed=3)
    predictor.save(tmp_path / "p", obj)
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == [
        "predictor.json",
        "references.safetensors",
        "variables.safetensors",
    ]
    meta = json.loads((tmp_path / "p" / "predictor.json").read_text())
    assert meta["net"]["attention"] == attention and meta["crop_size"] == CROP and meta["num_references"] == 5
    loaded, loaded_obj = load_onboarded(tmp_path / "p", _encoder())
    assert loaded.net == predictor.net
    np.testing.assert_array_equal(loaded.predict(loaded_obj, queries), predictor.predict(obj, queries))
    np.testing.assert_array_equal(loaded_obj.rotations, obj.rotations)
    with pytest.raises(ValueError, match="fingerprint.*fake-1.*fake-0"):
        Predictor.load(tmp_path / "p", _encoder(seed=1))
    with pytest.raises(ValueError, match="no predictor.json"):
        Predictor.load(tmp_path / "missing", _encoder())


def test_retrieval_scores_survive_save_and_load_and_pick_references(tmp_path):
    net = model.EffGRot(embed_dim=32, depth=2, num_heads=4, retrieval_dim=8)
    variables = model.init_variables(net, jax.random.key(0), (CROP // 8, CROP // 8, CHANNELS))
    predictor = Predictor(net, variables, _encoder(), crop_size=CROP)
    ref_R = np.asarray(rotations.random_rotations(jax.random.key(3), (5,)))
    obj = predictor.onboard(_images(5), ref_R)
    queries = _images(4, seed=4)
    R, scores = predictor.predict(obj, queries, return_scores=True)
    assert scores.shape == (4, 5)
    np.testing.assert_array_equal(R, predictor.predict(obj, queries))
    np.testing.assert_array_equal(predictor.retrieve(obj, scores), ref_R.astype(np.float32)[scores.argmax(-1)])
    with pytest.raises(ValueError, match=r"`scores` must be \(Q, 5\)"):
        predictor.retrieve(obj, scores[:, :3])
    predictor.save(tmp_path / "p", obj)
    loaded, loaded_obj = load_onboarded(tmp_path / "p", _encoder())
    assert loaded.net.retrieval_dim == 8 and loaded.estimate == "regression"
    np.testing.assert_array_equal(loaded.predict(loaded_obj, queries, return_scores=True)[1], scores)
    # The estimate is saved with the model, and predict answers by it.
    retrieving = predictor.with_estimate("retrieval")
    np.testing.assert_array_equal(retrieving.predict(obj, queries), predictor.retrieve(obj, scores))
    np.testing.assert_array_equal(
        retrieving.predict_latents(obj, predictor.encode(queries)), predictor.retrieve(obj, scores)
    )
    retrieving.save(tmp_path / "r", obj)
    reloaded, reloaded_obj = load_onboarded(tmp_path / "r", _encoder())
    assert reloaded.estimate == "retrieval"
    np.testing.assert_array_equal(reloaded.predict(reloaded_obj, queries), predictor.retrieve(obj, scores))


def test_a_net_without_a_retrieval_head_retrieves_by_latents(tmp_path):
    predictor = _predictor()
    ref_R = np.asarray(rotations.random_rotations(jax.random.key(5), (6,)))
    ref_images, queries = _images(6, seed=5), _images(4, seed=6)
    obj = predictor.onboard(ref_images, ref_R)
    latents = predictor.encode(queries)
    stats = predictor.latent_stats
    nearest = baselines.latent_nearest_neighbour(obj.latents, ref_R, latents, stats["mean"], stats["std"])[0]
    retrieving = predictor.with_estimate("retrieval")
    np.testing.assert_allclose(retrieving.predict(obj, queries), nearest, atol=1e-6)
    np.testing.assert_allclose(retrieving.predict_latents(obj, latents), nearest, atol=1e-6)
    # The scores it ranked by come back on request, from either estimate.
    regressed, scores = predictor.predict(obj, queries, return_scores=True)
    chex.assert_shape(scores, (4, 6))
    np.testing.assert_allclose(predictor.retrieve(obj, scores), nearest, atol=1e-6)
    np.testing.assert_allclose(regressed, predictor.predict(obj, queries), atol=1e-6)
    # A query that is a reference retrieves that reference.
    np.testing.assert_allclose(retrieving.predict(obj, ref_images[2:3]), ref_R[2:3], atol=1e-6)
    retrieving.save(tmp_path / "r", obj)
    loaded, loaded_obj = load_onboarded(tmp_path / "r", _encoder())
    np.testing.assert_allclose(loaded.predict(loaded_obj, queries), nearest, atol=1e-6)
    with pytest.raises(ValueError, match="saved without them; onboard them again"):
        retrieving.predict(loaded_obj._replace(latents=None), queries)
    with pytest.raises(ValueError, match="scores rank the references by their latents"):
        predictor.predict(loaded_obj._replace(latents=None), queries, return_scores=True)


def test_bad_inputs_raise(onboarded):
    predictor, _, ref_R = onboarded
    images = _images(6)
    nan_images = images.astype(np.float32) / 255.0
    nan_images[0, 0, 0, 0] = np.nan
    cases = [
        ((images[0], ref_R), "`images` must have rank 4"),
        ((images[..., :2], ref_R), "`images` must have 3"),
        ((images.astype(np.int32), ref_R), "`images` must be uint8 or float"),
        ((nan_images, ref_R), "`images` contains NaN"),
        ((images.astype(np.float32), ref_R), r"`images` must lie in \[0, 1\]"),
        ((images, ref_R * 1.01), "`rotations` are not rotations"),
        ((images, -ref_R), "`rotations` contains reflections"),
        ((images[:0], ref_R[:0]), "`images` is empty"),
        ((images, ref_R[:5]), "same count"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            predictor.onboard(*args)
    with pytest.raises(ValueError, match="`images` must have rank 4"):
        predictor.predict(onboarded[1], images[0])
    with pytest.raises(ValueError, match="call `onboard"):
        _predictor().predict(None, images)
    with pytest.raises(ValueError, match="`query_latents` has latent shape"):
        predictor.predict_latents(onboarded[1], np.zeros((2, 3, 3, CHANNELS), np.float32))
    with pytest.raises(ValueError, match="crop_size"):
        Predictor(predictor.net, predictor.variables, predictor.encoder, crop_size=20)
    with pytest.raises(ValueError, match="built for 4 channels"):
        Predictor(predictor.net, predictor.variables, predictor.encoder, crop_size=32)


def test_full_frames_go_through_crop_cameras():
    from effgrot_jax import crop_camera

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (4, 120, 160, 3), dtype=np.uint8)
    boxes = [[2, 3, 30, 28], [120, 5, 36, 30], [4, 85, 32, 32], [125, 88, 30, 30]]  # near the four corners
    K = np.array([[90.0, 0, 79.5], [0, 90.0, 59.5], [0, 0, 1]])
    R = np.asarray(rotations.random_rotations(jax.random.key(2), (4,)))
    predictor = _predictor()
    crops, R_ray = crop_camera.cut_views(frames, boxes, K, CROP)
    from_frames = predictor.onboard_frames(frames, boxes, K, R)
    from_crops = predictor.onboard(crops, np.swapaxes(R_ray, 1, 2) @ R)
    np.testing.assert_allclose(from_frames.references.tokens, from_crops.references.tokens, atol=1e-5)
    predicted = predictor.predict_frames(from_frames, frames, boxes, K)
    np.testing.assert_allclose(predicted, R_ray @ predictor.predict(from_crops, crops), atol=1e-5)
    assert not np.allclose(predicted, predictor.predict(from_crops, crops), atol=1e-2)  # far off axis at the corners
    with pytest.raises(ValueError, match="boxes_xywh"):
        predictor.predict_frames(from_frames, frames, boxes[:3], K)


def test_average_interpolates_parameters_and_refuses_other_models():
    first, net = _predictor(), model.EffGRot(embed_dim=32, depth=2, num_heads=4)
    other = model.init_variables(net, jax.random.key(5), (CROP // 8, CROP // 8, CHANNELS))
    second = Predictor(net, {**other, "latent_stats": first.variables["latent_stats"]}, _encoder(), CROP)
    for weight, expected in ((0.0, first), (1.0, second)):
        chex.assert_trees_all_close(average(first, second, weight).variables, expected.variables, atol=1e-7)
    halfway = average(first, second, 0.5).variables["params"]
    chex.assert_trees_all_close(
        halfway,
        jax.tree.map(lambda a, b: (a + b) / 2, first.variables["params"], second.variables["params"]),
        atol=1e-7,
    )
    with pytest.raises(ValueError, match="weight"):
        average(first, second, 1.5)
    deeper = model.EffGRot(embed_dim=32, depth=3, num_heads=4)
    deeper_variables = model.init_variables(deeper, jax.random.key(6), (CROP // 8, CROP // 8, CHANNELS))
    with pytest.raises(ValueError, match="cannot average nets"):
        average(first, Predictor(deeper, deeper_variables, _encoder(), CROP), 0.5)
    shifted = {**second.variables, "latent_stats": {"mean": jnp.ones(CHANNELS), "std": jnp.ones(CHANNELS)}}
    with pytest.raises(ValueError, match="latent statistics"):
        average(first, Predictor(net, shifted, _encoder(), CROP), 0.5)
