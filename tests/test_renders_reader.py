"""effgrot_jax.datasets.renders on a hand-written format-version-1 folder (no GL needed)."""

from __future__ import annotations

import json
from pathlib import Path

import chex
import numpy as np
import pytest

from data_gen import writer
from effgrot_jax.datasets.renders import open_renders
from effgrot_jax.datasets.types import ObjectViews

SIZE, VIEWS = 16, 3


def _rotation_about_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _write_dataset(root: Path, splits=("train", "val", "test")) -> dict:
    rng = np.random.default_rng(0)
    objects = []
    for i, split in enumerate(splits):
        name = f"obj{i}"
        rgba = rng.integers(0, 256, (VIEWS, SIZE, SIZE, 4), dtype=np.uint8)
        rgba[:, :, : SIZE // 2, 3] = 0  # left half transparent, right half opaque
        rgba[:, :, SIZE // 2 :, 3] = 255
        files = {f"views/{v:04d}.png": writer.encode_png(rgba[v]) for v in range(VIEWS)}
        R = np.stack([_rotation_about_z(0.3 * v + i) for v in range(VIEWS)])
        arrays = {
            "R": R,
            "t": np.tile([0.0, 0.0, 3.0], (VIEWS, 1)),
            "K": np.tile(np.eye(3), (VIEWS, 1, 1)),
            "crop_box": np.tile([0, 0, 32, 32], (VIEWS, 1)),
            "render_size": np.int64(32),
        }
        (root / "objects").mkdir(parents=True, exist_ok=True)
        writer.write_folder_atomic(root / "objects" / name, files, arrays)
        objects.append({"name": name, "source": f"test:{i}", "split": split, "num_views": VIEWS})
    manifest = {
        "format": "effgrot-renders",
        "format_version": 1,
        "settings": {},
        "seed": 0,
        "versions": {},
        "complete": True,
        "objects": objects,
        "failed": [],
    }
    writer.write_json_atomic(root / "manifest.json", manifest)
    return manifest


def test_loads_objects(tmp_path):
    _write_dataset(tmp_path)
    ds = open_renders(tmp_path)
    assert ds.root == tmp_path and ds.complete and len(ds) == 3
    assert ds.object_names() == ["obj0", "obj1", "obj2"]
    assert ds.object_names("val") == ["obj1"] and ds.object_names("test") == ["obj2"]
    views = ds.load("obj1")
    assert isinstance(views, ObjectViews) and views.name == "obj1"
    chex.assert_shape(views.images, (VIEWS, SIZE, SIZE, 3))
    chex.assert_shape(views.masks, (VIEWS, SIZE, SIZE))
    assert views.images.dtype == np.uint8 and views.rotations.dtype == np.float32 and views.masks.dtype == bool
    assert not views.masks[:, :, : SIZE // 2].any() and views.masks[:, :, SIZE // 2 :].all()
    np.testing.assert_allclose(views.rotations[2], _rotation_about_z(0.6 + 1), atol=1e-6)


def test_round_trips_rgb_exactly(tmp_path):
    _write_dataset(tmp_path)
    rng = np.random.default_rng(0)
    first = rng.integers(0, 256, (VIEWS, SIZE, SIZE, 4), dtype=np.uint8)
    np.testing.assert_array_equal(open_renders(tmp_path).load("obj0").images[0], first[0, ..., :3])


def test_bad_split_and_unknown_object(tmp_path):
    _write_dataset(tmp_path)
    ds = open_renders(tmp_path)
    with pytest.raises(ValueError, match="split"):
        ds.object_names("training")
    with pytest.raises(ValueError, match="nope"):
        ds.load("nope")


def test_missing_view_is_reported(tmp_path):
    _write_dataset(tmp_path)
    (tmp_path / "objects" / "obj0" / "views" / "0001.png").unlink()
    with pytest.raises(ValueError, match="1 of 3 views missing"):
        open_renders(tmp_path).load("obj0")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m.update(format="something-else"), "format"),
        (lambda m: m.update(format_version=2), "format_version 2"),
        (lambda m: m.update(objects=[]), "no objects"),
    ],
)
def test_invalid_manifests(tmp_path, edit, message):
    manifest = _write_dataset(tmp_path)
    edit(manifest)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=message):
        open_renders(tmp_path)


def test_missing_folder_manifest_or_json(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        open_renders(tmp_path / "absent")
    with pytest.raises(ValueError, match="no manifest.json"):
        open_renders(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        open_renders(tmp_path)
