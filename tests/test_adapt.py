"""Test-time adaptation (adapt.py): the net fine-tuned on one object's references at onboarding."""

import chex
import jax
import numpy as np
import pytest
from test_predictor import CROP, _encoder, _images, _predictor

from effgrot_jax import (
    adapt,
    augment,
    estimates,
    inplane,
    protocol,
    rotations,
    segmenter,
    segmenter_objective,
    symmetry,
)
from effgrot_jax.datasets.types import ObjectViews
from effgrot_jax.predictor import load_onboarded


def _rotations(n, seed=1):
    return np.asarray(rotations.random_rotations(jax.random.key(seed), (n,)))


def test_rolled_copies_of_a_view_form_one_group():
    views = _rotations(4)
    _, rolled = inplane.augment_inplane(np.zeros((4, 8, 8, 3), np.uint8), views)
    groups = adapt.viewpoint_groups(rolled)
    assert groups.shape == (4, len(inplane.INPLANE_ANGLES_DEG))
    assert sorted(groups.reshape(-1).tolist()) == list(range(len(rolled)))
    axes = rolled[:, 2, :]
    for row in groups:  # one camera axis per group, a different one per group
        np.testing.assert_allclose(axes[row], np.broadcast_to(axes[row[0]], axes[row].shape), atol=1e-5)
    assert len({tuple(np.round(axes[row[0]], 4)) for row in groups}) == 4
    chex.assert_shape(adapt.viewpoint_groups(views), (4, 1))


def test_adaptation_lowers_the_held_out_loss_and_is_deterministic():
    predictor = _predictor()
    latents = predictor.encode(_images(12))
    ref_R = _rotations(12)
    config = adapt.AdaptConfig(steps=40, learning_rate=3e-3, seed=0)
    params, losses = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config)
    again, same_losses = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config)
    chex.assert_trees_all_equal(params, again)
    np.testing.assert_array_equal(losses, same_losses)
    chex.assert_shape(losses, (40,))
    assert losses[-5:].mean() < 0.9 * losses[:5].mean()  # random images: only relative rotations can be learnt
    chex.assert_trees_all_equal_structs(params, predictor.variables["params"])
    other, _ = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config._replace(seed=1))
    assert not np.allclose(np.asarray(other["head_fc2"]["kernel"]), np.asarray(params["head_fc2"]["kernel"]))


def test_an_adapted_object_predicts_with_its_own_parameters_and_survives_save_and_load(tmp_path):
    plain = _predictor()
    adapting = plain.with_adapt_steps(5)
    images, ref_R, queries = _images(8), _rotations(8), _images(3, seed=4)
    assert plain.onboard(images, ref_R).params is None
    obj = adapting.onboard(images, ref_R)
    assert obj.params is not None
    assert not np.allclose(adapting.predict(obj, queries), plain.predict(plain.onboard(images, ref_R), queries))
    adapting.save(tmp_path / "obj", obj)
    loaded, loaded_obj = load_onboarded(tmp_path / "obj", _encoder())
    assert loaded.adapt_steps == 5
    chex.assert_trees_all_equal(loaded_obj.params, jax.tree.map(np.asarray, obj.params))
    np.testing.assert_allclose(loaded.predict(loaded_obj, queries), adapting.predict(obj, queries), atol=1e-6)
    chex.assert_trees_all_equal(loaded.variables["params"], jax.tree.map(np.asarray, plain.variables["params"]))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(steps=-1), "steps"),
        (dict(learning_rate=0.0), "learning_rate"),
        (dict(splits=0), "splits"),
        (dict(held_out=1.0), "held_out"),
    ],
)
def test_bad_settings_raise_before_any_step(change, message):
    with pytest.raises(ValueError, match=message):
        adapt.check_config(adapt.AdaptConfig()._replace(**change))


def test_a_predictor_refuses_a_negative_number_of_steps():
    with pytest.raises(ValueError, match="steps"):
        _predictor().with_adapt_steps(-2)


def test_rolled_references_adapt_on_every_copy_unless_only_the_first_is_asked_for():
    predictor = _predictor()
    images, views = _images(6), _rotations(6)
    rolled_images, rolled = inplane.augment_inplane(images, views)
    first = adapt.viewpoint_groups(rolled)[:, 0]
    config = adapt.AdaptConfig(steps=3)
    assert config.all_copies
    rolled_latents = predictor.encode(rolled_images)
    latents = predictor.encode(rolled_images[first])
    on_first, _ = adapt.adapt_params(predictor.net, predictor.variables, latents, rolled[first], config)
    first_copies, _ = adapt.adapt_params(
        predictor.net, predictor.variables, rolled_latents, rolled, config._replace(all_copies=False)
    )
    chex.assert_trees_all_close(first_copies, on_first, atol=1e-6)
    every, _ = adapt.adapt_params(predictor.net, predictor.variables, rolled_latents, rolled, config)
    assert not np.allclose(every["head_fc2"]["kernel"], on_first["head_fc2"]["kernel"])


def test_one_viewpoint_cannot_be_held_out_from_itself():
    predictor = _predictor()
    _, rolled = inplane.augment_inplane(np.zeros((1, 8, 8, 3), np.uint8), _rotations(1))
    latents = predictor.encode(_images(len(rolled)))
    with pytest.raises(ValueError, match="2 viewpoints"):
        adapt.adapt_params(predictor.net, predictor.variables, latents, rolled, adapt.AdaptConfig(steps=1))
    with pytest.raises(ValueError, match="2 viewpoints"):
        config = adapt.AdaptConfig(steps=1, all_copies=False)
        adapt.adapt_params(predictor.net, predictor.variables, latents, rolled, config)


def test_the_adaptation_rate_is_a_setting_of_the_model_that_it_saves(tmp_path):
    plain = _predictor()
    images, ref_R = _images(8), _rotations(8)
    fast, slow = plain.with_adapt_steps(3, learning_rate=1e-3), plain.with_adapt_steps(3)
    assert slow.adapt_learning_rate == adapt.AdaptConfig().learning_rate
    assert fast.with_adapt_steps(5).adapt_learning_rate == 1e-3
    config = adapt.AdaptConfig(steps=3, learning_rate=1e-3)
    direct, _ = adapt.adapt_params(plain.net, plain.variables, plain.encode(images), ref_R, config)
    fast_params = fast.onboard(images, ref_R).params
    chex.assert_trees_all_close(fast_params, direct, atol=1e-6)
    slow_params = slow.onboard(images, ref_R).params
    assert not np.allclose(slow_params["head_fc2"]["kernel"], fast_params["head_fc2"]["kernel"])
    fast.save(tmp_path / "model")
    assert load_onboarded(tmp_path / "model", _encoder())[0].adapt_learning_rate == 1e-3
    with pytest.raises(ValueError, match="learning_rate"):
        plain.with_adapt_steps(3, learning_rate=0.0)


WIDTHS = (4, 8)


def _plain_backgrounds(rng, n, size):
    return np.broadcast_to(rng.integers(0, 256, (n, 1, 1, 3), dtype=np.uint8), (n, size, size, 3)).copy()


@pytest.fixture
def plain_segmenter_views(monkeypatch):
    """Segmenter adaptation on plain-colour backgrounds without corruption: no photos needed."""
    views = (_plain_backgrounds, augment.Corruption(shift=0.0, scale=0.0, photometric=False))
    monkeypatch.setattr(adapt, "segmenter_views", lambda: views)


def _discs(n, size=CROP, seed=0):
    """Images (n, S, S, 3) uint8 of one grey-blue disc each on black, and their masks (n, S, S) bool."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    centres = rng.uniform(0.35 * size, 0.65 * size, (n, 2))
    masks = np.stack([(yy - cy) ** 2 + (xx - cx) ** 2 < (0.3 * size) ** 2 for cy, cx in centres])
    return (masks[..., None] * np.array([90, 110, 160], np.uint8)).astype(np.uint8), masks


def test_segmenter_adaptation_fits_the_object_and_is_deterministic(plain_segmenter_views):
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP), symmetries=2)
    images, masks = _discs(8)
    config = adapt.SegmenterAdaptConfig(steps=30, learning_rate=1e-2, batch_size=8)
    adapted, losses = adapt.adapt_segmenter(seg, images, masks, config)
    again, same_losses = adapt.adapt_segmenter(seg, images, masks, config)
    chex.assert_trees_all_equal(adapted.variables, again.variables)
    np.testing.assert_array_equal(losses, same_losses)
    chex.assert_shape(losses, (30,))
    assert losses[-5:].mean() < 0.7 * losses[:5].mean()
    assert adapted._replace(variables=None) == seg._replace(variables=None)  # its settings kept
    chex.assert_trees_all_equal_structs(adapted.variables, seg.variables)
    other, _ = adapt.adapt_segmenter(seg, images, masks, config._replace(seed=1))
    assert not np.allclose(
        np.asarray(other.variables["params"]["Conv_0"]["kernel"]), adapted.variables["params"]["Conv_0"]["kernel"]
    )


@pytest.mark.parametrize(
    "images, masks, message",
    [
        (np.zeros((2, CROP, CROP, 3), np.float32), np.ones((2, CROP, CROP), bool), "uint8"),
        (np.zeros((2, CROP, CROP, 3), np.uint8), np.ones((2, CROP, CROP // 2), bool), "masks"),
        (np.zeros((2, CROP, CROP, 3), np.uint8), np.zeros((2, CROP, CROP), bool), "empty"),
    ],
)
def test_segmenter_adaptation_rejects_bad_references(images, masks, message):
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    with pytest.raises(ValueError, match=message):
        adapt.adapt_segmenter(seg, images, masks, adapt.SegmenterAdaptConfig(steps=1))


def test_onboarding_with_masks_adapts_the_segmenter_for_references_and_queries(tmp_path, plain_segmenter_views):
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    plain = _predictor().with_segmenter(seg)
    adapting = plain.with_segmenter_adapt_steps(3)
    images, masks = _discs(6)
    ref_R, queries = _rotations(6), _discs(3, seed=5)[0]
    assert adapting.onboard(images, ref_R).segmenter is None  # no masks: the model's segmenter
    obj = adapting.onboard(images, ref_R, masks=masks)
    direct, _ = adapt.adapt_segmenter(seg, images, masks, adapting.segmenter_adapt_config)
    chex.assert_trees_all_close(obj.segmenter, direct.variables, atol=1e-6)
    behind = plain.with_segmenter(direct)  # the same as a model whose segmenter is the adapted one
    np.testing.assert_allclose(obj.latents, behind.encode(images), atol=1e-5)
    np.testing.assert_allclose(adapting.encode_queries(queries, obj), behind.encode_queries(queries), atol=1e-5)
    expected = behind.predict(behind.onboard(images, ref_R), queries)
    np.testing.assert_allclose(adapting.predict(obj, queries), expected, atol=1e-5)
    adapting.save(tmp_path / "obj", obj)
    loaded, loaded_obj = load_onboarded(tmp_path / "obj", _encoder())
    assert loaded.segmenter_adapt_steps == 3
    chex.assert_trees_all_close(loaded_obj.segmenter, jax.tree.map(np.asarray, obj.segmenter), atol=0)
    np.testing.assert_allclose(loaded.predict(loaded_obj, queries), expected, atol=1e-5)
    with pytest.raises(ValueError, match="has none"):
        _predictor().with_segmenter_adapt_steps(3)
    with pytest.raises(ValueError, match="masks"):
        adapting.onboard(images, ref_R, masks=masks[:4])
    with pytest.raises(ValueError, match="as the images"):
        adapting.onboard(images, ref_R, masks=masks[:, :8])
    with pytest.raises(ValueError, match="onboarded with an adapted segmenter"):
        adapting.with_segmenter_adapt_steps(0).with_segmenter(None).predict(obj, queries)
    wider = segmenter.Segmenter((4, 16), segmenter.init_variables(jax.random.key(0), (4, 16), CROP))
    with pytest.raises(ValueError, match="onboarded with an adapted segmenter"):
        adapting.with_segmenter(wider).encode_queries(queries, obj)


def test_the_segmenter_also_adapts_on_extra_views_with_masks(plain_segmenter_views):
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    adapting = _predictor().with_segmenter(seg).with_segmenter_adapt_steps(3).with_adapt_steps(1, 3e-3)
    images, masks = _discs(4)
    extra_images, extra_masks = _discs(5, seed=3)
    extra = dict(extra_images=extra_images, extra_rotations=_rotations(5, seed=4))
    on_both = adapting.onboard(images, _rotations(4), masks=masks, **extra, extra_masks=extra_masks).segmenter
    both_images, both_masks = np.concatenate([images, extra_images]), np.concatenate([masks, extra_masks])
    direct, _ = adapt.adapt_segmenter(seg, both_images, both_masks, adapting.segmenter_adapt_config)
    chex.assert_trees_all_close(on_both, direct.variables, atol=1e-6)
    on_references = adapting.onboard(images, _rotations(4), masks=masks, **extra).segmenter  # extra views without masks
    references_only, _ = adapt.adapt_segmenter(seg, images, masks, adapting.segmenter_adapt_config)
    chex.assert_trees_all_close(on_references, references_only.variables, atol=1e-6)


def test_segmenter_adaptation_puts_references_where_the_shipped_segmenter_was_trained():
    from effgrot_jax.configs import segmenter_machined

    data = segmenter_machined.get_config().data
    shipped_mix = {**data.background_mix.to_dict(), "clutter": 0.0, "clutter_views": None}
    assert segmenter_objective.SHIPPED_BACKGROUNDS == augment.BackgroundMix(**shipped_mix)
    assert segmenter_objective.SHIPPED_CORRUPTION == augment.Corruption(**data.corruption.to_dict())


def test_the_protocol_onboards_views_with_masks_through_the_adapted_segmenter(plain_segmenter_views):
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    adapting = _predictor().with_segmenter(seg).with_segmenter_adapt_steps(2)
    images, masks = _discs(10)
    obj = ObjectViews("disc", images, _rotations(10), masks)
    assert protocol.onboards_with_masks(adapting, obj) and not protocol.onboards_with_masks(
        adapting.with_segmenter_adapt_steps(0), obj
    )
    with pytest.raises(ValueError, match="images and masks"):
        protocol.onboards_with_masks(adapting, obj._replace(masks=None))
    errors = protocol.per_query_errors(adapting, [obj], [4])[4]["disc"]
    ref_idx, query_idx = protocol.split_references(obj.rotations, 4)
    onboarded = adapting.onboard(images[ref_idx], obj.rotations[ref_idx], masks=masks[ref_idx])
    expected = rotations.geodesic_angle_deg(adapting.predict(onboarded, images[query_idx]), obj.rotations[query_idx])
    np.testing.assert_allclose(errors["model"], expected, atol=1e-3)
    # Other query crops of the same references, through the segmenter this onboarding adapted.
    twin = obj._replace(query_images=np.ascontiguousarray(images[:, ::-1]))
    from_obj = protocol.twin_predictions(adapting, protocol.object_predictions(adapting, obj, 4), twin, 4)
    afresh = protocol.object_predictions(adapting, twin, 4)
    np.testing.assert_allclose(from_obj["model"], afresh["model"], atol=1e-5)
    assert from_obj["onboarded"].segmenter is not None


def test_query_views_put_each_reference_cut_out_by_its_mask_on_a_background(plain_segmenter_views):
    images, masks = _discs(5)
    images[~masks] = 255  # what lies outside the mask is not the object's and is cut away
    copies = adapt.query_views(images, masks, 3, seed=0)
    chex.assert_shape(copies, (3, 5, CROP, CROP, 3))
    assert copies.dtype == np.uint8
    np.testing.assert_array_equal(copies[:, masks], np.broadcast_to(images[masks], copies[:, masks].shape))
    outside = copies[:, ~masks].astype(int)
    assert (outside != 255).any(axis=-1).all()  # the white outside the masks is gone (these draws hold no white)
    assert not np.array_equal(copies[0], copies[1])  # the backgrounds differ between copies
    np.testing.assert_array_equal(adapt.query_views(images, masks, 3, seed=0), copies)
    assert not np.array_equal(adapt.query_views(images, masks, 3, seed=1), copies)
    with pytest.raises(ValueError, match="copies"):
        adapt.query_views(images, masks, 0)
    with pytest.raises(ValueError, match="empty"):
        adapt.query_views(images, np.zeros_like(masks), 2)


def test_adaptation_predicts_held_out_views_from_their_query_copies():
    predictor = _predictor()
    latents, others = predictor.encode(_images(10)), predictor.encode(_images(10, seed=7))
    ref_R, config = _rotations(10), adapt.AdaptConfig(steps=3, learning_rate=3e-3)
    plain, plain_losses = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config)
    same, same_losses = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config, latents[None])
    chex.assert_trees_all_close(same, plain, atol=1e-5)  # one copy that is the reference itself: no change
    np.testing.assert_allclose(same_losses, plain_losses, atol=1e-5)
    copies = np.stack([others, latents])
    moved, _ = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config, copies)
    assert not np.allclose(np.asarray(moved["head_fc2"]["kernel"]), np.asarray(plain["head_fc2"]["kernel"]))
    with pytest.raises(ValueError, match="query_latents"):
        adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config, latents)


def test_held_out_views_are_themselves_half_the_time_and_each_copy_alike():
    views, copies = 4000, 4
    view_ids = np.arange(views, dtype=np.float32).reshape(views, 1, 1, 1)
    ref_latents = -1.0 - view_ids  # view v itself: -1 - v; its copy c: 10000 c + v
    query_latents = np.stack([10000.0 * c + view_ids for c in range(1, copies + 1)])
    held = np.arange(views)[::-1]
    shown = np.asarray(adapt._held_out_latents(jax.random.key(0), ref_latents, held, query_latents)).reshape(-1)
    itself = shown < 0
    np.testing.assert_array_equal(np.where(itself, -1.0 - shown, shown % 10000), held)  # each the view it holds out
    copy_shares = np.bincount((shown[~itself] // 10000).astype(int), minlength=copies + 1)[1:] / views
    assert abs(itself.mean() - 0.5) < 0.03, itself.mean()
    np.testing.assert_allclose(copy_shares, 0.5 / copies, atol=0.03)
    other_key = np.asarray(adapt._held_out_latents(jax.random.key(1), ref_latents, held, query_latents))
    assert not np.array_equal(other_key.reshape(-1), shown)


def test_onboarding_with_masks_adapts_the_net_on_query_copies_encoded_as_queries(tmp_path, plain_segmenter_views):
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    adapting = _predictor().with_segmenter(seg).with_adapt_steps(3, 3e-3)
    copying = adapting.with_adapt_query_views(2)
    images, masks = _discs(6)
    ref_R, queries = _rotations(6), _discs(3, seed=5)[0]
    assert copying.uses_masks and not adapting.uses_masks and not copying.with_adapt_steps(0).uses_masks
    without_masks = copying.onboard(images, ref_R)
    chex.assert_trees_all_close(without_masks.params, adapting.onboard(images, ref_R, masks=masks).params, atol=1e-6)
    obj = copying.onboard(images, ref_R, masks=masks)
    copies = adapt.query_views(images, masks, 2, copying.adapt_config.seed)
    query_latents = np.stack([copying.encode_queries(c) for c in copies])
    direct, _ = adapt.adapt_params(
        copying.net, copying.variables, copying.encode(images), ref_R, copying.adapt_config, query_latents
    )
    chex.assert_trees_all_close(obj.params, direct, atol=1e-5)
    assert not np.allclose(np.asarray(obj.params["head_fc2"]["kernel"]), without_masks.params["head_fc2"]["kernel"])
    assert protocol.onboards_with_masks(copying, ObjectViews("disc", images, ref_R, masks))
    copying.save(tmp_path / "obj", obj)
    loaded, loaded_obj = load_onboarded(tmp_path / "obj", _encoder())
    assert loaded.adapt_query_views == 2
    np.testing.assert_allclose(loaded.predict(loaded_obj, queries), copying.predict(obj, queries), atol=1e-5)
    with pytest.raises(ValueError, match="adapt_query_views"):
        adapting.with_adapt_query_views(-1)


def test_query_copies_are_made_of_the_rolled_references_in_their_order(monkeypatch, plain_segmenter_views):
    rolling = _predictor().with_adapt_steps(1, 3e-3).with_adapt_query_views(2).with_inplane_aug("always")
    images, masks = _discs(4)
    ref_R, made, adapted = _rotations(4), {}, {}
    query_views, adapt_params = adapt.query_views, adapt.adapt_params

    def recorded_views(views, view_masks, copies, seed):
        made.update(views=views, masks=view_masks, copies=query_views(views, view_masks, copies, seed))
        return made["copies"]

    def recorded_adaptation(net, variables, latents, view_rotations, config, query_latents, extra):
        adapted.update(rotations=view_rotations, query_latents=query_latents, extra=extra)
        return adapt_params(net, variables, latents, view_rotations, config, query_latents, extra)

    monkeypatch.setattr(adapt, "query_views", recorded_views)
    monkeypatch.setattr(adapt, "adapt_params", recorded_adaptation)
    rolling.onboard(images, ref_R, masks=masks)
    views, view_rotations = rolling.reference_views(images, ref_R)
    rolled = len(view_rotations)
    assert rolled == 4 * len(inplane.INPLANE_ANGLES_DEG)
    chex.assert_shape(made["views"], (rolled, CROP, CROP, 3))
    assert np.abs(made["views"].astype(int) - views).max() <= 1  # the rolled references, in their order
    lit = made["views"][..., 2] > 80  # the disc's blue (160) covering half a pixel or more, as the mask's > 0.5
    overlap = (lit & made["masks"]).sum((1, 2)) / (lit | made["masks"]).sum((1, 2))
    assert overlap.min() > 0.9  # each mask rolled with its view
    np.testing.assert_allclose(adapted["rotations"], view_rotations, atol=1e-6)
    chex.assert_shape(adapted["query_latents"], (2, rolled, *rolling.latent_shape))
    np.testing.assert_allclose(adapted["query_latents"][1], rolling.encode_queries(made["copies"][1]), atol=1e-5)


def test_extra_views_are_predicted_from_every_reference(monkeypatch):
    predictor = _predictor()
    latents, extra_latents = predictor.encode(_images(6)), predictor.encode(_images(9, seed=3))
    ref_R, extra_R = _rotations(6), _rotations(9, seed=2)
    config = adapt.AdaptConfig(steps=30, learning_rate=3e-3, extra_batch=4)
    extra = adapt.ExtraViews(extra_latents, extra_R)
    traced, object_loss = [], adapt.objective.object_loss

    def recorded_loss(net, variables, refs, refs_R, queries, queries_R, retrieval=None):
        traced.append((refs.shape[0], queries.shape[0]))
        return object_loss(net, variables, refs, refs_R, queries, queries_R, retrieval)

    monkeypatch.setattr(adapt.objective, "object_loss", recorded_loss)
    params, losses = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config, extra=extra)
    assert set(traced) == {(6, 4)}  # every reference kept, extra_batch extra views predicted
    again, same_losses = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config, extra=extra)
    chex.assert_trees_all_equal(params, again)
    np.testing.assert_array_equal(losses, same_losses)
    assert losses[-5:].mean() < 0.9 * losses[:5].mean()
    plain, _ = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, config)
    assert not np.allclose(np.asarray(plain["head_fc2"]["kernel"]), np.asarray(params["head_fc2"]["kernel"]))
    every = config._replace(steps=1, extra_batch=20)  # more than there are: all of them, in any order
    reversed_extra = adapt.ExtraViews(extra_latents[::-1], extra_R[::-1])
    first = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, every, extra=extra)[1]
    same = adapt.adapt_params(predictor.net, predictor.variables, latents, ref_R, every, extra=reversed_extra)[1]
    np.testing.assert_allclose(first, same, rtol=1e-5)
    one_view = adapt.adapt_params(predictor.net, predictor.variables, latents[:1], ref_R[:1], every, extra=extra)[1]
    assert np.isfinite(one_view).all()  # nothing held out, so one reference is enough


@pytest.mark.parametrize(
    "extra, copies, message",
    [
        (lambda lat, R: adapt.ExtraViews(lat[:, :1], R), False, "extra latents must be"),
        (lambda lat, R: adapt.ExtraViews(lat, R[:2]), False, "extra rotations must be"),
        (lambda lat, R: adapt.ExtraViews(lat[:0], R[:0]), False, "no views"),
        (lambda lat, R: adapt.ExtraViews(lat, R), True, "not both"),
    ],
)
def test_bad_extra_views_raise_before_any_step(extra, copies, message):
    predictor = _predictor()
    latents, ref_R = predictor.encode(_images(4)), _rotations(4)
    query_latents = latents[None] if copies else None
    with pytest.raises(ValueError, match=message):
        adapt.adapt_params(
            predictor.net, predictor.variables, latents, ref_R, None, query_latents, extra(latents, _rotations(4, 5))
        )
    with pytest.raises(ValueError, match="extra_batch"):
        adapt.check_config(adapt.AdaptConfig(extra_batch=0))


def test_onboarding_with_extra_views_adapts_on_them_as_rendered_and_as_query_copies(monkeypatch, plain_segmenter_views):
    adapting = _predictor().with_adapt_steps(3, 3e-3)
    images, ref_R = _discs(5)[0], _rotations(5)
    extra_images, extra_masks = _discs(7, seed=9)
    extra_R = _rotations(7, seed=4)
    clean = adapt.ExtraViews(adapting.encode(extra_images), extra_R)
    direct, _ = adapt.adapt_params(
        adapting.net, adapting.variables, adapting.encode(images), ref_R, adapting.adapt_config, extra=clean
    )
    obj = adapting.onboard(images, ref_R, extra_images=extra_images, extra_rotations=extra_R)
    chex.assert_trees_all_close(obj.params, direct, atol=1e-5)
    seen = {}
    adapt_params = adapt.adapt_params

    def recorded(net, variables, latents, view_rotations, config, query_latents, extra):
        seen["extra"] = extra
        return adapt_params(net, variables, latents, view_rotations, config, query_latents, extra)

    monkeypatch.setattr(adapt, "adapt_params", recorded)
    adapting.onboard(images, ref_R, extra_images=extra_images, extra_rotations=extra_R, extra_masks=extra_masks)
    copies = adapt.query_views(extra_images, extra_masks, 1, adapting.adapt_config.seed)[0]
    chex.assert_shape(seen["extra"].latents, (14, *adapting.latent_shape))
    np.testing.assert_allclose(seen["extra"].latents[:7], clean.latents, atol=1e-5)
    np.testing.assert_allclose(seen["extra"].latents[7:], adapting.encode_queries(copies), atol=1e-5)
    np.testing.assert_allclose(seen["extra"].rotations, np.concatenate([extra_R, extra_R]), atol=1e-6)
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    turns = np.stack([np.linalg.matrix_power(quarter, i) for i in range(4)])
    adapting.onboard(images, ref_R, symmetries=turns, extra_images=extra_images, extra_rotations=extra_R)
    np.testing.assert_allclose(seen["extra"].rotations, symmetry.canonical_rotations(extra_R, turns), atol=1e-6)
    with pytest.raises(ValueError, match="adapts 0 steps"):
        adapting.with_adapt_steps(0).onboard(images, ref_R, extra_images=extra_images, extra_rotations=extra_R)
    with pytest.raises(ValueError, match="not both"):
        adapting.with_adapt_query_views(2).onboard(images, ref_R, extra_images=extra_images, extra_rotations=extra_R)
    with pytest.raises(ValueError, match="extra_rotations"):
        adapting.onboard(images, ref_R, extra_images=extra_images)
    with pytest.raises(ValueError, match="come with `extra_images`"):
        adapting.onboard(images, ref_R, extra_rotations=extra_R)
    with pytest.raises(ValueError, match="extra_masks"):
        adapting.onboard(images, ref_R, extra_images=extra_images, extra_rotations=extra_R, extra_masks=extra_masks[:2])


def test_extra_views_are_split_by_viewpoint_every_eighth_held_out():
    R = _rotations(10, seed=3)
    extra = adapt.ExtraViews(np.arange(20, dtype=np.float32).reshape(20, 1, 1, 1), np.concatenate([R, R]))
    kept, held = adapt.split_extra(extra)
    np.testing.assert_array_equal(held.latents.ravel(), [0, 8, 10, 18])  # viewpoints 0 and 8, each twice
    np.testing.assert_allclose(held.rotations, R[[0, 8, 0, 8]])
    chex.assert_shape(kept.latents, (16, 1, 1, 1))
    one = adapt.ExtraViews(extra.latents[[0, 10]], R[[0, 0]])  # one viewpoint: nothing to hold out
    kept, held = adapt.split_extra(one)
    assert kept is one and held is None


def test_onboarding_with_extra_views_chooses_the_objects_estimate_on_held_out_ones_and_saves_it(tmp_path):
    checking = _predictor().with_adapt_steps(2, 3e-3).with_estimate("checked_regression")
    dense_R = symmetry.axis_rotations((1.0, 0.0, 0.0), np.deg2rad(np.arange(0, 90, 10))).astype(np.float32)  # dense
    images = _discs(9)[0]
    extra_images, extra_R = _discs(9, seed=9)[0], _rotations(9, seed=4)
    obj = checking.onboard(images, dense_R, extra_images=extra_images, extra_rotations=extra_R)
    kept, held = adapt.split_extra(adapt.ExtraViews(checking.encode(extra_images), extra_R))
    direct, _ = adapt.adapt_params(
        checking.net, checking.variables, checking.encode(images), dense_R, checking.adapt_config, extra=kept
    )
    chex.assert_trees_all_close(obj.params, direct, atol=1e-5)  # adapted on the views not held out
    regressed, scores = checking.with_estimate("regression").predict_latents(obj, held.latents, return_scores=True)
    chosen = estimates.chosen_on_labelled("checked_regression", regressed, scores, dense_R, held.rotations)
    assert obj.estimate == (None if chosen == "checked_regression" else chosen)
    regressing = obj._replace(estimate="regression")  # the object's estimate is what predict_latents answers by
    np.testing.assert_array_equal(checking.predict_latents(regressing, held.latents), regressed)
    one_view = checking.onboard(images, dense_R, extra_images=extra_images[:1], extra_rotations=extra_R[:1])
    assert one_view.estimate is None and one_view.params is not None  # adapted on its one view, nothing to choose on
    sparse = checking.onboard(images[:5], _rotations(5), extra_images=extra_images, extra_rotations=extra_R)
    assert sparse.estimate is None  # never dense, so nothing to choose: the predictor's
    assert checking.onboard(images, dense_R).estimate is None  # no extra views
    retrieving = obj._replace(estimate="retrieval")
    assert checking.estimate_for(retrieving) == "retrieval" and checking.estimate_for(sparse) == "checked_regression"
    R, query_scores = checking.predict(retrieving, _discs(3, seed=11)[0], return_scores=True)
    np.testing.assert_array_equal(R, checking.retrieve(retrieving, query_scores))
    checking.save(tmp_path / "obj", retrieving)
    assert load_onboarded(tmp_path / "obj", checking.encoder)[1].estimate == "retrieval"
    checking.save(tmp_path / "plain", sparse)
    assert load_onboarded(tmp_path / "plain", checking.encoder)[1].estimate is None


def test_the_protocol_adapts_each_object_on_its_own_extra_views_encoded_once(monkeypatch):
    adapting = _predictor().with_adapt_steps(2, 3e-3)
    objects = [ObjectViews(name, _images(8, seed=s), _rotations(8, seed=s), None) for s, name in enumerate("ab")]
    extras = {o.name: ObjectViews(o.name, _images(5, seed=7 + s), _rotations(5), None) for s, o in enumerate(objects)}
    encoded, seen = [], []
    encode_extra_views, onboard_latents = adapting.encode_extra_views, adapting.onboard_latents

    def recorded_encode(images, *args):
        encoded.append(images)
        return encode_extra_views(images, *args)

    def recorded_onboard(latents, ref_rotations, symmetries=None, query_latents=None, extra=None):
        seen.append(extra)
        return onboard_latents(latents, ref_rotations, symmetries, query_latents, extra)

    monkeypatch.setattr(adapting, "encode_extra_views", recorded_encode)
    monkeypatch.setattr(adapting, "onboard_latents", recorded_onboard)
    errors = protocol.per_query_errors(adapting, objects, [3, 4], extra_views=extras)
    assert len(encoded) == 2 and all(np.array_equal(e, extras[o.name].images) for e, o in zip(encoded, objects))
    assert len(seen) == 4 and seen[0] is seen[1] and seen[2] is seen[3]
    np.testing.assert_allclose(seen[2].latents, adapting.encode(extras["b"].images), atol=1e-5)
    ref_idx, query_idx = protocol.split_references(objects[1].rotations, 4)
    obj = adapting.onboard(
        objects[1].images[ref_idx],
        objects[1].rotations[ref_idx],
        extra_images=extras["b"].images,
        extra_rotations=extras["b"].rotations,
    )
    direct = protocol.angular_errors_deg(
        adapting.predict(obj, objects[1].images[query_idx]), objects[1].rotations[query_idx]
    )
    np.testing.assert_allclose(errors[4]["b"]["model"], direct, atol=1e-3)
    with pytest.raises(ValueError, match="has none of object.*'b'"):
        protocol.per_query_errors(adapting, objects, [4], extra_views={"a": extras["a"]})
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    segmenting = adapting.with_segmenter(seg).with_segmenter_adapt_steps(1)
    with pytest.raises(ValueError, match="segmenter adapted to the references"):
        segmenting.encode_extra_views(extras["a"].images, extras["a"].rotations)


def test_extra_views_query_like_copies_go_through_each_query_power_in_turn():
    """With ``query_mask_choices`` the net adapts on copies through every power its queries will be encoded
    at: copy i of the extra views through the segmenter's own power for even i, through the choice for odd."""
    seg = segmenter.Segmenter(WIDTHS, segmenter.init_variables(jax.random.key(0), WIDTHS, CROP))
    plain = _predictor().with_adapt_steps(2, 3e-3).with_segmenter(seg)
    images, masks = _images(5, CROP), np.zeros((5, CROP, CROP), bool)
    masks[:, 4:12, 3:13] = True
    extra = plain.with_query_mask_choices([3]).encode_extra_views(images, _rotations(5), masks)
    copies = adapt.query_views(images, masks, 1, plain.adapt_config.seed)[0]
    through_p = plain.encode_queries(copies)
    through_p3 = plain.with_segmenter(seg._replace(query_mask_power=3.0)).encode_queries(copies)
    assert np.abs(through_p - through_p3).max() > 1e-3
    chex.assert_shape(extra.latents, (10, *through_p.shape[1:]))
    np.testing.assert_allclose(extra.latents[:5], plain.encode(images), atol=1e-5)
    np.testing.assert_allclose(extra.latents[5::2], through_p[0::2], atol=1e-5)
    np.testing.assert_allclose(extra.latents[6::2], through_p3[1::2], atol=1e-5)
    np.testing.assert_allclose(plain.encode_extra_views(images, _rotations(5), masks).latents[5:], through_p, atol=1e-5)
