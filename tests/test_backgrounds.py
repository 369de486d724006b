"""effgrot_jax.backgrounds: built-in backgrounds, image pools, crops, compositing."""

from __future__ import annotations

import chex
import cv2
import numpy as np
import pytest

from effgrot_jax import backgrounds


def test_builtin_backgrounds_are_reproducible_and_varied():
    a = backgrounds.builtin_backgrounds(np.random.default_rng(1), 8, 32)
    b = backgrounds.builtin_backgrounds(np.random.default_rng(1), 8, 32)
    chex.assert_shape(a, (8, 32, 32, 3))
    assert a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, backgrounds.builtin_backgrounds(np.random.default_rng(2), 8, 32))
    means = a.reshape(8, -1).mean(axis=1)
    assert np.std(means) > 5  # not all alike
    assert backgrounds.builtin_backgrounds(np.random.default_rng(0), 0, 32).shape == (0, 32, 32, 3)


def test_load_backgrounds_and_random_crops(tmp_path):
    (tmp_path / "sub").mkdir()
    red = np.zeros((40, 60, 3), np.uint8)
    red[..., 2] = 255  # BGR on disk
    cv2.imwrite(str(tmp_path / "sub" / "red.png"), red)
    cv2.imwrite(str(tmp_path / "big.jpg"), np.full((1200, 800, 3), 128, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "broken.png").write_bytes(b"not a png")
    pool = backgrounds.load_backgrounds(tmp_path, max_side=300)
    assert [p.shape for p in pool] == [(300, 200, 3), (40, 60, 3)]  # sorted by path, big one downscaled
    np.testing.assert_array_equal(pool[1][0, 0], [255, 0, 0])  # RGB in memory
    crops = backgrounds.random_crops(np.random.default_rng(0), pool, 20, 16)
    chex.assert_shape(crops, (20, 16, 16, 3))
    is_red = np.all(crops.reshape(20, -1, 3)[:, 0] == [255, 0, 0], axis=-1)
    assert 0 < is_red.sum() < 20  # both images are drawn


def test_load_backgrounds_errors(tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        backgrounds.load_backgrounds(tmp_path / "absent")
    with pytest.raises(ValueError, match="no readable images"):
        backgrounds.load_backgrounds(tmp_path)
    with pytest.raises(ValueError, match="empty"):
        backgrounds.random_crops(np.random.default_rng(0), [], 2, 8)


def test_composite_values():
    images = np.full((2, 4, 4, 3), 200, np.uint8)
    bgs = np.full((2, 4, 4, 3), 100, np.uint8)
    masks = np.zeros((2, 4, 4), bool)
    masks[0, :2] = True
    out = backgrounds.composite(images, masks, bgs)
    assert out.dtype == np.uint8
    assert np.all(out[0, :2] == 200) and np.all(out[0, 2:] == 100) and np.all(out[1] == 100)
    soft = backgrounds.composite(images, np.full((2, 4, 4), 0.25, np.float32), bgs)
    assert np.all(soft == 125)
    with pytest.raises(ValueError, match="must be"):
        backgrounds.composite(images, masks[:, :2], bgs)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        backgrounds.composite(images, np.full((2, 4, 4), 2.0), bgs)
