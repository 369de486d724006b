"""The foreground segmenter: shapes, storage, its place in front of the encoder, its training run."""

import json

import chex
import jax
import numpy as np
import pytest
from conftest import make_stub_encoder

from effgrot_jax import augment, segmenter, segmenter_objective, train_segmenter
from effgrot_jax.configs import segmenter as segmenter_config

WIDTHS = (4, 8)


def _with_output_bias(seg: segmenter.Segmenter, bias: float) -> segmenter.Segmenter:
    """The segmenter with its last convolution answering ``bias`` everywhere (weights zeroed)."""
    params = jax.tree.map(np.asarray, seg.variables)["params"]
    last = max((k for k in params if k.startswith("Conv_")), key=lambda k: int(k.split("_")[1]))
    params[last] = {"kernel": np.zeros_like(params[last]["kernel"]), "bias": np.full_like(params[last]["bias"], bias)}
    return seg._replace(variables={"params": params})


@pytest.fixture(scope="module")
def seg():
    return segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, 16))


def test_shapes_and_range(seg):
    images = np.random.default_rng(0).random((3, 16, 16, 3), np.float32)
    probabilities = segmenter.foreground(seg.widths, seg.variables, images)
    chex.assert_shape(probabilities, (3, 16, 16))
    assert 0.0 < float(probabilities.min()) and float(probabilities.max()) < 1.0
    on_black = segmenter.remove_background(seg.widths, seg.variables, images)
    np.testing.assert_allclose(on_black, images * np.asarray(probabilities)[..., None], rtol=1e-6)


def test_bad_widths_raise():
    with pytest.raises(ValueError, match="multiple of 4"):
        segmenter.init_variables(jax.random.key(0), (4, 8, 16), 18)
    with pytest.raises(ValueError, match="positive"):
        segmenter.check_widths((), 16)


def test_save_load_round_trip(tmp_path, seg):
    segmenter.save(tmp_path / "s", seg)
    loaded = segmenter.load(tmp_path / "s")
    images = np.random.default_rng(1).random((2, 16, 16, 3), np.float32)
    assert loaded.widths == WIDTHS
    np.testing.assert_array_equal(
        segmenter.logits(WIDTHS, loaded.variables, images), segmenter.logits(WIDTHS, seg.variables, images)
    )
    with pytest.raises(ValueError, match="no segmenter.json"):
        segmenter.load(tmp_path / "missing")


def test_in_front_of_the_encoder_blacks_out_what_it_calls_background(seg):
    encoder = make_stub_encoder()
    images = np.random.default_rng(2).random((2, 16, 16, 3), np.float32)
    all_background = segmenter.in_front_of(encoder, _with_output_bias(seg, -30.0))
    all_object = segmenter.in_front_of(encoder, _with_output_bias(seg, 30.0))
    np.testing.assert_allclose(all_background.apply(all_background.params, images), 0.0, atol=1e-6)
    np.testing.assert_allclose(
        all_object.apply(all_object.params, images), encoder.apply(encoder.params, images), rtol=1e-5
    )
    assert all_object.fingerprint.startswith(encoder.fingerprint + "+seg-")
    assert all_object.fingerprint != all_background.fingerprint


def test_symmetries_average_the_flipped_and_turned_views(seg):
    images = np.random.default_rng(3).random((2, 16, 16, 3), np.float32)
    plain = lambda x: np.asarray(segmenter.foreground(WIDTHS, seg.variables, x))  # noqa: E731
    np.testing.assert_array_equal(np.asarray(segmenter.foreground(WIDTHS, seg.variables, images, 1)), plain(images))
    flipped = plain(images[:, :, ::-1])[:, :, ::-1]
    np.testing.assert_allclose(
        segmenter.foreground(WIDTHS, seg.variables, images, 2), (plain(images) + flipped) / 2, rtol=1e-5, atol=1e-6
    )
    assert not np.allclose(flipped, plain(images), atol=1e-4)  # the segmenter alone is not symmetric
    all_eight = lambda x: np.asarray(segmenter.foreground(WIDTHS, seg.variables, x, 8))  # noqa: E731
    turned = np.rot90(images, 1, (1, 2)).copy()
    np.testing.assert_allclose(all_eight(turned), np.rot90(all_eight(images), 1, (1, 2)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(all_eight(images.transpose(0, 2, 1, 3)), all_eight(images).transpose(0, 2, 1), atol=1e-6)
    with pytest.raises(ValueError, match="symmetries"):
        segmenter.foreground(WIDTHS, seg.variables, images, 3)


def test_symmetries_are_stored_and_change_the_fingerprint(tmp_path, seg):
    segmenter.save(tmp_path / "s", seg._replace(symmetries=8))
    assert segmenter.load(tmp_path / "s").symmetries == 8
    encoder = make_stub_encoder()
    one, eight = (segmenter.in_front_of(encoder, seg._replace(symmetries=n)).fingerprint for n in (1, 8))
    assert one != eight  # at 1 the key is as before symmetries existed: loading the shipped models checks it


def test_query_symmetries_are_stored_and_give_the_queries_segmenter(tmp_path, seg):
    both = seg._replace(symmetries=8, query_symmetries=1)
    segmenter.save(tmp_path / "s", both)
    loaded = segmenter.load(tmp_path / "s")
    assert (loaded.symmetries, loaded.query_symmetries) == (8, 1)
    assert segmenter.for_queries(loaded).symmetries == 1 and segmenter.for_queries(seg) is seg
    encoder = make_stub_encoder()
    assert (
        segmenter.in_front_of(encoder, segmenter.for_queries(both)).fingerprint
        == segmenter.in_front_of(encoder, seg).fingerprint
        != segmenter.in_front_of(encoder, both).fingerprint
    )
    meta = json.loads((tmp_path / "s" / segmenter.METADATA).read_text())
    (tmp_path / "s" / segmenter.METADATA).write_text(json.dumps({**meta, "query_symmetries": 3}))
    with pytest.raises(ValueError, match="symmetries"):
        segmenter.load(tmp_path / "s")


def test_mask_power_fades_background_faster_and_is_stored_for_queries(tmp_path, seg):
    images = np.random.default_rng(4).random((2, 16, 16, 3), np.float32)
    p = np.asarray(segmenter.foreground(WIDTHS, seg.variables, images))
    plain = seg._replace(recentre=False)
    np.testing.assert_allclose(
        segmenter.prepare(plain._replace(mask_power=3.0), images), images * p[..., None] ** 3, rtol=1e-5, atol=1e-7
    )
    np.testing.assert_array_equal(segmenter.prepare(plain, images), images * p[..., None])  # power 1: as before
    np.testing.assert_allclose(  # recentred on p > 0.5 whatever the power
        segmenter.prepare(seg._replace(mask_power=3.0), images),
        segmenter.centre_foreground(images * p[..., None] ** 3, p),
        rtol=1e-5,
        atol=1e-6,
    )
    queries_only = seg._replace(query_mask_power=3.0)
    segmenter.save(tmp_path / "s", queries_only)
    loaded = segmenter.load(tmp_path / "s")
    assert (loaded.mask_power, loaded.query_mask_power) == (1.0, 3.0) and segmenter.queries_apart(loaded)
    assert segmenter.for_queries(loaded).mask_power == 3.0 and not segmenter.queries_apart(seg)
    assert not segmenter.queries_apart(seg._replace(query_mask_power=1.0))
    encoder = make_stub_encoder()
    assert (
        segmenter.in_front_of(encoder, loaded).fingerprint  # references as before: their caches stay valid
        == segmenter.in_front_of(encoder, seg).fingerprint
        != segmenter.in_front_of(encoder, segmenter.for_queries(loaded)).fingerprint
    )
    meta = json.loads((tmp_path / "s" / segmenter.METADATA).read_text())
    for bad in (-2, "three"):
        (tmp_path / "s" / segmenter.METADATA).write_text(json.dumps({**meta, "query_mask_power": bad}))
        with pytest.raises(ValueError, match=f"`query_mask_power` must be a positive number, got {bad!r}"):
            segmenter.load(tmp_path / "s")


def test_centre_foreground_moves_the_centroid_to_the_centre_and_leaves_empty_crops():
    images = np.zeros((3, 16, 16, 3), np.float32)
    images[0, 2:6, 3:9] = 1.0  # centroid (3.5, 5.5)
    images[1, 9:13, 10:14] = 0.5
    images[1, 9, 10] = 0.0  # an asymmetric shape: its centroid is not its box's centre
    centred = np.asarray(segmenter.centre_foreground(images, images[..., 0] > 0))
    for moved, original in zip(centred[:2], images[:2], strict=True):
        rows, cols = np.nonzero(moved[..., 0] > 0)
        weights = moved[rows, cols, 0]
        np.testing.assert_allclose(
            [np.average(rows, weights=weights), np.average(cols, weights=weights)], 7.5, atol=1e-4
        )
        np.testing.assert_allclose(moved.sum(), original.sum(), rtol=1e-5)  # moved inside the crop: nothing lost
    np.testing.assert_array_equal(centred[2], images[2])


def test_recentre_is_stored_and_changes_the_fingerprint(tmp_path, seg):
    segmenter.save(tmp_path / "s", seg._replace(recentre=False))
    assert segmenter.load(tmp_path / "s").recentre is False
    encoder = make_stub_encoder()
    assert (
        segmenter.in_front_of(encoder, seg).fingerprint
        != segmenter.in_front_of(encoder, seg._replace(recentre=False)).fingerprint
    )


def test_corrupted_masks_follow_the_jittered_box():
    rng = np.random.default_rng(3)
    images = np.zeros((6, 32, 32, 3), np.uint8)
    images[:, 10:22, 8:20] = 200
    masks = images[..., 0] > 0
    jitter = augment.Corruption(shift=0.2, scale=0.2, photometric=False)
    out, out_masks = augment.corrupt_views_and_masks(images, masks, rng, jitter, None)
    chex.assert_shape(out_masks, (6, 32, 32))
    assert not np.array_equal(out_masks > 0.5, masks)  # the boxes moved
    object_pixels = out[..., 0] > 100
    assert np.mean(object_pixels == (out_masks > 0.5)) > 0.97  # up to the interpolated edge


def _smoke_config(data: str, steps: int):
    config = segmenter_config.get_config()
    config.widths = WIDTHS
    config.data.update(path=data, crop_size=32, max_objects=4, val_objects=2)
    config.data.background_mix.update(clutter=0.0, clutter_views=None)
    config.train.update(num_steps=steps, batch_size=4, warmup_steps=1, every_steps=2)
    return config


def test_training_is_deterministic_resumes_and_exports(tmp_path, tiny_renders):
    train_segmenter.train_and_evaluate(_smoke_config(str(tiny_renders), 4), tmp_path / "a")
    train_segmenter.train_and_evaluate(_smoke_config(str(tiny_renders), 2), tmp_path / "b")
    out = train_segmenter.train_and_evaluate(_smoke_config(str(tiny_renders), 4), tmp_path / "b")  # resumes at 2
    records = [[json.loads(x) for x in (tmp_path / r / "metrics.jsonl").read_text().splitlines()] for r in "ab"]
    assert [r["step"] for r in records[0]] == [2, 4] == [r["step"] for r in records[1]]
    assert records[0] == records[1]
    assert all(np.isfinite(r["loss"]) and 0.0 <= r["val_iou"] <= 1.0 for r in records[0])
    assert segmenter.load(out).widths == WIDTHS


def test_training_starts_from_a_saved_segmenter_with_grey_objects(tmp_path, tiny_renders):
    first = train_segmenter.train_and_evaluate(_smoke_config(str(tiny_renders), 2), tmp_path / "first")
    config = _smoke_config(str(tiny_renders), 2)
    config.init.checkpoint = str(first)
    config.data.grey_object_prob = 0.5
    config.data.stub_prob = 0.5
    config.train.update(lr=0.0, end_lr=0.0)  # no update: the export must be the segmenter it started from
    out = train_segmenter.train_and_evaluate(config, tmp_path / "second")
    chex.assert_trees_all_close(segmenter.load(out).variables, segmenter.load(first).variables)
    config.widths = (8, 8)
    with pytest.raises(ValueError, match="`init.checkpoint`.*widths"):
        train_segmenter.train_and_evaluate(config, tmp_path / "third")


def test_training_refuses_bad_settings(tmp_path, tiny_renders):
    config = _smoke_config(str(tiny_renders), 4)
    config.train.warmup_steps = 4
    with pytest.raises(ValueError, match="warmup_steps"):
        train_segmenter.train_and_evaluate(config, tmp_path / "c")
    config = _smoke_config(str(tiny_renders), 4)
    config.data.val_objects = 0
    with pytest.raises(ValueError, match="val_objects"):
        train_segmenter.train_and_evaluate(config, tmp_path / "e")
    with pytest.raises(ValueError, match="data.path"):
        train_segmenter.train_and_evaluate(_smoke_config("", 4), tmp_path / "d")
    config = _smoke_config(str(tiny_renders), 4)
    config.data.stub_prob = 1.5
    with pytest.raises(ValueError, match=r"stub_prob` must be in \[0, 1\]"):
        train_segmenter.train_and_evaluate(config, tmp_path / "f")
    assert not (tmp_path / "f").exists()
    config = _smoke_config(str(tiny_renders), 4)
    config.train.thin_weight = -1.0
    with pytest.raises(ValueError, match="thin_weight"):
        train_segmenter.train_and_evaluate(config, tmp_path / "g")
    assert not (tmp_path / "g").exists()


def test_thin_parts_are_the_rods_an_opening_removes():
    masks = np.zeros((1, 32, 32), np.float32)
    masks[0, 8:24, 8:24] = 1.0  # a 16 px block
    masks[0, 15:17, 24:31] = 1.0  # a 2 px rod out of its side
    thin = np.asarray(segmenter_objective.thin_parts(masks))
    chex.assert_shape(thin, masks.shape)
    assert thin[0, 15:17, 24:31].all() and thin[0, 8:24, 8:24].sum() == 0 == thin[0, :15].sum()
    with pytest.raises(ValueError, match="odd width"):
        segmenter_objective.thin_parts(masks, 4)


def test_thin_weight_raises_the_loss_where_the_rods_are_missed(seg):
    images = np.random.default_rng(0).uniform(size=(2, 16, 16, 3)).astype(np.float32)
    masks = np.zeros((2, 16, 16), np.float32)
    masks[:, 4:12, 4:12] = 1.0
    masks[:, 7:9, 12:16] = 1.0
    background_only = _with_output_bias(seg, -1.0)
    plain, weighted = (
        float(segmenter_objective.loss_fn(WIDTHS, background_only.variables, images, masks, w)) for w in (0.0, 4.0)
    )
    assert weighted > plain
    logits = segmenter.logits(WIDTHS, background_only.variables, images)
    dice = 1.0 - (2.0 * (jax.nn.sigmoid(logits) * masks).sum((1, 2)) + 1.0) / (
        jax.nn.sigmoid(logits).sum((1, 2)) + masks.sum((1, 2)) + 1.0
    )
    unweighted = float(train_segmenter.optax.sigmoid_binary_cross_entropy(logits, masks).mean() + dice.mean())
    assert plain == pytest.approx(unweighted, rel=1e-5)  # weight 0: the loss of the segmenters trained before it
