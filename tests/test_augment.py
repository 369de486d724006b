import hashlib
import json

import chex
import numpy as np
import pytest

from effgrot_jax import augment, backgrounds


def _disc_views(n=4, size=32, radius=8):
    yy, xx = np.mgrid[0:size, 0:size]
    mask = (yy - (size - 1) / 2) ** 2 + (xx - (size - 1) / 2) ** 2 <= radius**2
    images = np.zeros((n, size, size, 3), np.uint8)
    images[:, mask] = (200, 40, 40)
    return images, np.repeat(mask[None], n, 0)


def test_jitter_moves_and_scales_the_object_within_the_bounds():
    images, masks = _disc_views(n=64)
    rng = np.random.default_rng(0)
    _, out_masks = augment.jitter_crops(images, masks.astype(np.float32), rng, shift=0.1, scale=0.2)
    size = images.shape[1]
    ys, xs = np.mgrid[0:size, 0:size]
    centres = np.stack([((m * xs).sum() / m.sum(), (m * ys).sum() / m.sum()) for m in out_masks])
    offsets = centres - (size - 1) / 2
    areas = out_masks.sum(axis=(1, 2)) / masks[0].sum()
    # a shift of the box by d moves the object by -d / factor; factor in [0.8, 1.2]
    assert np.abs(offsets).max() <= 0.1 * size / 0.8 + 0.5
    assert np.abs(offsets).max() > 0.05 * size  # it does move
    assert 1 / 1.2**2 - 0.1 <= areas.min() and areas.max() <= 1 / 0.8**2 + 0.1
    assert areas.max() - areas.min() > 0.3


def test_no_corruption_no_background_is_the_identity():
    images, masks = _disc_views()
    out = augment.corrupt_views(images, masks, np.random.default_rng(0), augment.NONE, None)
    np.testing.assert_array_equal(out, images)


def test_corruption_is_deterministic_and_fills_outside_the_object():
    images, masks = _disc_views()
    source = augment.BackgroundMix(black=0, plain=0, builtin=1, photo=0).source()
    corruption = augment.Corruption(shift=0.05, scale=0.05, photometric=True, occluder_prob=0.5)
    a = augment.corrupt_views(images, masks, np.random.default_rng(3), corruption, source)
    b = augment.corrupt_views(images, masks, np.random.default_rng(3), corruption, source)
    np.testing.assert_array_equal(a, b)
    corner = a[:, :3, :3].reshape(len(a), -1)
    assert corner.std(axis=1).max() > 0 or np.abs(corner.astype(int)).sum() > 0  # background, not black


def test_background_mix_draws_every_kind(tmp_path):
    photo = np.random.default_rng(0).integers(0, 255, (40, 50, 3), np.uint8)
    import cv2

    cv2.imwrite(str(tmp_path / "p.png"), photo)
    draw = augment.BackgroundMix(black=1, plain=1, builtin=1, photo=1, photos=str(tmp_path)).source()
    out = draw(np.random.default_rng(0), 200, 16)
    flat = out.reshape(200, -1, 3)
    black = (flat.max(axis=(1, 2)) == 0).sum()
    plain = ((flat.std(axis=1).max(axis=1) == 0) & (flat.max(axis=(1, 2)) > 0)).sum()
    assert 20 < black < 80 and 20 < plain < 80


def test_bad_input_is_refused():
    images, masks = _disc_views()
    with pytest.raises(ValueError, match="masks"):
        augment.corrupt_views(images, None, np.random.default_rng(0), augment.Corruption(), None)
    with pytest.raises(ValueError, match="uint8"):
        augment.corrupt_views(images.astype(np.float32), masks, np.random.default_rng(0), augment.NONE, None)
    with pytest.raises(ValueError, match="photos"):
        augment.BackgroundMix(photo=1.0, photos="/no/such/folder").source()
    with pytest.raises(ValueError, match="shift"):
        augment.Corruption(shift=0.9)
    assert backgrounds.builtin_backgrounds(np.random.default_rng(0), 1, 8).shape == (1, 8, 8, 3)


def test_clean_prob_keeps_that_share_of_views_as_rendered():
    images, masks = _disc_views(n=400)
    corruption = augment.Corruption(shift=0.1, scale=0.1, photometric=True, clean_prob=0.25)
    out = augment.corrupt_views(images, masks, np.random.default_rng(0), corruption, None)
    unchanged = np.all(out == images, axis=(1, 2, 3)).mean()
    assert 0.18 < unchanged < 0.32


def test_clutter_pastes_other_objects_over_the_base_background(make_renders):
    pool = make_renders(splits={"train": 2}, num_views=4)
    draw = augment.BackgroundMix(black=1, plain=0, builtin=0, photo=0, clutter=1, clutter_views=str(pool)).source()
    out = draw(np.random.default_rng(0), 100, 32)
    chex.assert_shape(out, (100, 32, 32, 3))
    drawn = out.reshape(100, -1).max(axis=1) > 0
    assert 20 < drawn.sum() < 80  # black alone stays black; clutter shows an object
    np.testing.assert_array_equal(out, draw(np.random.default_rng(0), 100, 32))


def test_paste_clutter_adds_nothing_where_the_pasted_mask_is_empty():
    images, masks = _disc_views(n=2, size=32, radius=6)
    base = np.full((32, 32, 3), 17, np.uint8)
    out = augment.paste_clutter(base, images, masks, np.random.default_rng(0), count=2)
    changed = np.any(out != base, axis=-1)
    assert 0 < changed.mean() < 0.5
    assert np.all(out[~changed] == 17)


def test_remix_colours_permutes_channels_and_keeps_the_pixels():
    image = np.random.default_rng(0).integers(0, 256, (8, 8, 3), np.uint8)
    outs = [augment.remix_colours(image, np.random.default_rng(s)) for s in range(40)]
    grey = [o for o in outs if np.all(o[..., 0] == o[..., 1])]
    coloured = [o for o in outs if not np.all(o[..., 0] == o[..., 1])]
    assert grey and coloured
    for o in coloured:
        assert sorted(tuple(o[0, 0])) == sorted(tuple(image[0, 0]))


def test_grey_objects_greys_some_views_keeps_black_and_draws_nothing_at_zero():
    rng = np.random.default_rng(0)
    images = np.zeros((40, 16, 16, 3), np.uint8)
    images[:, 4:12, 4:12] = rng.integers(0, 256, (40, 8, 8, 3), np.uint8)
    out = augment.grey_objects(images, np.random.default_rng(1), 0.5)
    grey = np.all(out[..., 0] == out[..., 1], axis=(1, 2)) & np.all(out[..., 1] == out[..., 2], axis=(1, 2))
    assert 5 < grey.sum() < 35
    assert np.array_equal(out[~grey], images[~grey])
    assert np.all(out[grey][:, :4] == 0)  # black stays black
    level = images[grey][:, 4:12, 4:12].astype(np.float32).mean(-1)
    gain = out[grey][:, 4:12, 4:12, 0].astype(np.float32).sum((1, 2)) / level.sum((1, 2))
    assert np.all((gain > 0.75) & (gain < 1.65))  # shaded grey, brightness kept within the drawn gain
    untouched = np.random.default_rng(2)
    assert augment.grey_objects(images, untouched, 0.0) is images
    assert untouched.random() == np.random.default_rng(2).random()
    with pytest.raises(ValueError, match="prob"):
        augment.grey_objects(images, rng, 1.5)


def test_add_stubs_grows_objects_by_thin_rods_in_their_colour_and_draws_nothing_at_zero():
    images = np.zeros((40, 32, 32, 3), np.uint8)
    images[:, 12:20, 12:20] = (200, 100, 50)
    masks = images[..., 0] > 0
    out, out_masks = augment.add_stubs(images, masks, np.random.default_rng(1), 0.5)
    chex.assert_shape(out_masks, masks.shape)
    assert out_masks.dtype == masks.dtype
    grown = (out_masks & ~masks).sum((1, 2))
    assert 5 < np.count_nonzero(grown) < 35 and np.all(out_masks >= masks)  # about half the views, never shrunk
    assert np.array_equal(out[grown == 0], images[grown == 0])
    new = out_masks & ~masks
    assert np.all(out[new].astype(int).sum(-1) > 0)  # the rods are drawn where the mask grew ...
    assert np.all(out[~out_masks] == 0)  # ... and nowhere else
    ratio = out[new][:, 0].astype(float) / np.maximum(out[new][:, 2], 1)
    np.testing.assert_allclose(ratio, 4.0, rtol=0.1)  # the object's hue, shaded
    again = augment.add_stubs(images, masks, np.random.default_rng(1), 0.5)
    assert np.array_equal(again[0], out) and np.array_equal(again[1], out_masks)
    untouched = np.random.default_rng(2)
    assert augment.add_stubs(images, masks, untouched, 0.0)[0] is images
    assert untouched.random() == np.random.default_rng(2).random()
    with pytest.raises(ValueError, match="prob"):
        augment.add_stubs(images, masks, untouched, -0.1)


def test_photo_grey_prob_greys_photo_crops():
    mix = augment.BackgroundMix(black=0, plain=0, builtin=0, photo=1, photo_grey_prob=1.0)
    out = mix.source()(np.random.default_rng(0), 4, 32)
    assert np.all(out[..., 0] == out[..., 1]) and np.all(out[..., 1] == out[..., 2])
    assert out.std() > 5  # still a photo
    coloured = augment.BackgroundMix(black=0, plain=0, builtin=0, photo=1).source()(np.random.default_rng(0), 4, 32)
    assert not np.all(coloured[..., 0] == coloured[..., 1])
    with pytest.raises(ValueError, match="photo_grey_prob"):
        augment.BackgroundMix(photo_grey_prob=-0.1).source()


def test_clutter_needs_its_views_and_new_fields_keep_old_cache_keys():
    with pytest.raises(ValueError, match="clutter_views"):
        augment.BackgroundMix(clutter=1.0).source()
    with pytest.raises(ValueError, match="photo_colour_prob"):
        augment.BackgroundMix(photo_colour_prob=2.0).source()
    from effgrot_jax import latent_cache

    plain = latent_cache.background_key("mix", 2, mix=augment.BackgroundMix(photo=0))
    first_fields = {"black": 0.15, "plain": 0.1, "builtin": 0.2, "photo": 0, "photos": None}  # the key before clutter
    digest = hashlib.sha1(json.dumps(first_fields, sort_keys=True).encode()).hexdigest()[:10]
    assert plain == f"mix{digest}2"
    assert plain != latent_cache.background_key("mix", 2, mix=augment.BackgroundMix(photo=0, photo_colour_prob=0.5))
    assert plain != latent_cache.background_key("mix", 2, mix=augment.BackgroundMix(photo=0, photo_grey_prob=0.5))
