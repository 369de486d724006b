"""effgrot_jax.photos: fixed splits of registry-wheel photos, read from installed packages or wheels."""

from __future__ import annotations

import zipfile

import cv2
import numpy as np
import pytest

from effgrot_jax import photos


def test_splits_are_disjoint_and_the_test_photos_never_train():
    names = {split: {p.name for p in chosen} for split, chosen in photos.SPLITS.items()}
    assert names["train"] < names["train_wide"]
    held_out = names["test"] | names["val"]
    assert not held_out & names["train_wide"]
    assert not names["test"] & names["val"]
    assert all(len(p.requirement.split("==")) == 2 for chosen in photos.SPLITS.values() for p in chosen)


def test_photo_dir_reads_installed_files_and_wheels_without_the_network(tmp_path, monkeypatch):
    image = np.random.default_rng(0).integers(0, 255, (30, 40, 3), np.uint8)
    ok, encoded = cv2.imencode(".png", image)
    assert ok
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    with zipfile.ZipFile(wheels / "no_such_package-1.0-py3-none-any.whl", "w") as wheel:
        wheel.writestr("no_such_package/data/pic.png", encoded.tobytes())
    split = (
        photos.Photo("installed", "scikit-image==0.26.0", "skimage/data/astronaut.png"),
        photos.Photo("from_wheel", "no-such-package==1.0", "no_such_package/data/pic.png"),
    )
    monkeypatch.setitem(photos.SPLITS, "mini", split)
    folder = photos.photo_dir("mini", root=tmp_path)
    assert sorted(p.name for p in folder.iterdir()) == ["from_wheel.png", "installed.png"]
    np.testing.assert_array_equal(cv2.imread(str(folder / "from_wheel.png")), image)
    assert cv2.imread(str(folder / "installed.png")).shape == (512, 512, 3)
    assert photos.folder(folder) == folder


def test_bad_photo_names_fail_clearly(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="photo split must be one of"):
        photos.photo_dir("holiday", root=tmp_path)
    with pytest.raises(ValueError, match="split name .* or a folder"):
        photos.folder(tmp_path / "missing")
    (tmp_path / "wheels").mkdir()
    with zipfile.ZipFile(tmp_path / "wheels" / "no_such_package-1.0-py3-none-any.whl", "w") as wheel:
        wheel.writestr("no_such_package/other.png", b"")
    missing = photos.Photo("gone", "no-such-package==1.0", "no_such_package/data/pic.png")
    monkeypatch.setitem(photos.SPLITS, "mini", (missing,))
    with pytest.raises(ValueError, match="has no no_such_package/data/pic.png"):
        photos.photo_dir("mini", root=tmp_path)
