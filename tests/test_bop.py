"""BOP loader on a tiny fixture written in the BOP on-disk format (as LINEMOD is distributed)."""

import json
from pathlib import Path

import chex
import cv2
import jax
import numpy as np
import pytest

from effgrot_jax import crop_camera, rotations
from effgrot_jax.datasets import bop
from effgrot_jax.datasets.crops import crop_square, mask_box, square_box
from effgrot_jax.datasets.types import EvalObject

HEIGHT, WIDTH = 120, 160
COLOURS = {1: (255, 0, 0), 2: (0, 255, 0)}
K_FIXTURE = [500.0, 0, WIDTH / 2, 0, 500.0, HEIGHT / 2, 0, 0, 1]
SECOND_BOX, SECOND_COLOUR = [120, 80, 24, 24], (120, 0, 0)  # a second instance of object 1 (extras)


def _box(obj_id: int, im_id: int) -> list[int]:
    return [10 + 15 * im_id + 70 * (obj_id - 1), 20 + 5 * im_id, 30, 20]  # x, y, w, h


def write_bop(root: Path, split: str, scene_id: int, num_images: int, seed: int, extras: bool = False) -> dict:
    """One scene with objects 1 and 2 in every image; returns the rotations {(obj, im): R}.

    ``extras``: every image also holds a second, darker instance of object 1 (``SECOND_BOX``,
    rotation under key ``(1, im, 2)``) and an instance of object 2 with visib_fract 0 (not drawn)."""
    scene = root / split / f"{scene_id:06d}"
    (scene / "rgb").mkdir(parents=True)
    (scene / "mask_visib").mkdir()
    R_all = np.asarray(rotations.random_rotations(jax.random.key(seed), (num_images, 2)), np.float64)
    gt, info, camera, truth = {}, {}, {}, {}
    for im_id in range(num_images):
        image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
        gt[str(im_id)], info[str(im_id)] = [], []
        for gt_index, obj_id in enumerate((1, 2)):
            x, y, w, h = _box(obj_id, im_id)
            image[y : y + h, x : x + w] = COLOURS[obj_id]
            mask = np.zeros((HEIGHT, WIDTH), np.uint8)
            mask[y : y + h, x : x + w] = 255
            cv2.imwrite(str(scene / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png"), mask)
            R = R_all[im_id, gt_index]
            truth[(obj_id, im_id)] = R
            gt[str(im_id)].append(
                {"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": [0.0, 0.0, 800.0], "obj_id": obj_id}
            )
            info[str(im_id)].append(
                {"bbox_obj": [x, y, w, h], "bbox_visib": [x, y, w, h], "px_count_visib": w * h, "visib_fract": 1.0}
            )
        if extras:
            x, y, w, h = SECOND_BOX
            image[y : y + h, x : x + w] = SECOND_COLOUR
            truth[(1, im_id, 2)] = R_all[im_id, 0] @ np.diag([1.0, -1.0, -1.0])
            gt[str(im_id)] += [
                {"cam_R_m2c": truth[(1, im_id, 2)].reshape(-1).tolist(), "cam_t_m2c": [0, 0, 900.0], "obj_id": 1},
                {"cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [0, 0, 900.0], "obj_id": 2},
            ]
            info[str(im_id)] += [
                {"bbox_obj": SECOND_BOX, "bbox_visib": SECOND_BOX, "visib_fract": 0.8},
                {"bbox_obj": [5, 5, 20, 20], "bbox_visib": [-1, -1, -1, -1], "visib_fract": 0.0},
            ]
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        camera[str(im_id)] = {"cam_K": K_FIXTURE, "depth_scale": 1.0}
    for name, data in (("scene_gt", gt), ("scene_gt_info", info), ("scene_camera", camera)):
        (scene / f"{name}.json").write_text(json.dumps(data))
    return truth


@pytest.fixture
def bop_root(tmp_path):
    root = tmp_path / "lm"
    (root / "models").mkdir(parents=True)
    (root / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 100.0}, "2": {"diameter": 120.0}}))
    truth = {"train": write_bop(root, "train", 0, 4, seed=0), "test": write_bop(root, "test", 1, 3, seed=1)}
    return root, truth


def test_square_crop_geometry():
    image = np.zeros((50, 60, 3), np.uint8)
    image[10:20, 30:50] = 200  # a 20 x 10 box at x=30, y=10
    assert square_box([30, 10, 20, 10], margin=0.0) == (30, 5, 20)
    assert square_box([30, 10, 20, 10], margin=0.25) == (25, 0, 30)
    crop = crop_square(image, [30, 10, 20, 10], size=20, margin=0.0)
    chex.assert_shape(crop, (20, 20, 3))
    assert crop[10, 10, 0] == 200 and crop[0, 10, 0] == 0 and crop[19, 10, 0] == 0
    assert crop[5:15, :, 0].min() == 200
    # A box over the image border: the outside is black, the inside kept.
    edge = crop_square(image, [50, 10, 20, 10], size=20, margin=0.0)
    assert edge[10, 0, 0] == 0 and edge[:, 10:].max() == 0
    mask = crop_square(image[..., 0] > 0, [30, 10, 20, 10], size=20, margin=0.0)
    assert mask.dtype == np.bool_ and mask.sum() == 200
    assert mask_box(image[..., 0] > 0) == [30.0, 10.0, 20.0, 10.0]
    assert mask_box(np.zeros((4, 4), bool)) is None
    with pytest.raises(ValueError, match="box_xywh"):
        crop_square(image, [0, 0, 0, 5], 8)


def test_views_rotations_are_row_major_cam_R_m2c(bop_root):
    root, truth = bop_root
    views = bop.load_bop_views(root, 2, "train", crop_size=16, margin=0.0, correction="none")
    assert views.name == "obj_000002"
    chex.assert_shape(views.images, (4, 16, 16, 3))
    chex.assert_shape(views.masks, (4, 16, 16))
    expected = np.stack([truth["train"][(2, i)] for i in range(4)])
    np.testing.assert_allclose(views.rotations, expected, atol=1e-6)
    assert not np.allclose(views.rotations, np.swapaxes(expected, 1, 2), atol=1e-2)
    # The crop is the object's box: its centre has the object's colour; the box fills the middle rows.
    np.testing.assert_array_equal(views.images[:, 8, 8], np.tile(COLOURS[2], (4, 1)))
    assert views.masks[:, 4:12].all() and not views.masks[:, 0].any()


def test_labels_are_in_the_crop_camera_of_each_box(bop_root):
    root, truth = bop_root
    raw = np.stack([truth["train"][(2, i)] for i in range(4)])
    K = np.reshape(K_FIXTURE, (3, 3))
    centres = np.stack([crop_camera.square_crop_centre(_box(2, i), 0.1) for i in range(4)])
    rays = np.stack([crop_camera.box_crop_camera(K, _box(2, i))[0] for i in range(4)])
    for correction, expected in (
        ("warp", np.swapaxes(rays, 1, 2) @ raw),
        ("rotate", crop_camera.to_crop_camera(raw, K, centres)),
    ):
        views = bop.load_bop_views(root, 2, "train", crop_size=16, correction=correction)
        np.testing.assert_allclose(views.rotations, expected, atol=1e-5)
        assert not np.allclose(views.rotations, raw, atol=1e-2)  # these boxes are off-centre
        assert np.all(views.images[:, 8, 8] == COLOURS[2])
    (root / "train" / "000000" / "scene_camera.json").unlink()
    with pytest.raises(ValueError, match="scene_camera.json"):
        bop.load_bop_views(root, 2, "train")


def test_detections_match_each_instance_and_skip_undetected(bop_root, tmp_path):
    root, truth = bop_root
    wrong = [0, 0, 12, 12]
    dets = [
        {"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": wrong, "score": 0.95},  # misses: not chosen
        {"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": _box(1, 0), "score": 0.2},
        {"scene_id": 1, "image_id": 2, "category_id": 1, "bbox": wrong, "score": 0.8},  # the only one, misses
        {"scene_id": 1, "image_id": 1, "category_id": 2, "bbox": _box(2, 1), "score": 0.8},
    ]
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(dets))
    views = bop.load_bop_views(
        root, 1, "test", crop_size=16, margin=0.0, detections=bop.load_detections(path), correction="none"
    )
    assert len(views.images) == 1  # image 1 has no detection of object 1, image 2 none overlapping it
    np.testing.assert_array_equal(views.images[0, 8, 8], COLOURS[1])
    np.testing.assert_allclose(views.rotations, truth["test"][(1, 0)][None], atol=1e-6)


def test_two_instances_get_their_own_detections_and_invisible_ones_are_skipped(tmp_path):
    root = tmp_path / "lm"
    (root / "models").mkdir(parents=True)
    (root / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 1.0}, "2": {"diameter": 1.0}}))
    truth = write_bop(root, "test", 0, 2, seed=3, extras=True)
    dets = [
        {"scene_id": 0, "image_id": im, "category_id": 1, "bbox": b, "score": s}
        for im in range(2)
        for b, s in ((SECOND_BOX, 0.9), (_box(1, im), 0.5))
    ]
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(dets))
    views = bop.load_bop_views(
        root, 1, "test", crop_size=16, margin=0.0, detections=bop.load_detections(path), correction="none"
    )
    assert len(views.images) == 4
    np.testing.assert_array_equal(views.images[:, 8, 8], [COLOURS[1], SECOND_COLOUR] * 2)
    np.testing.assert_allclose(
        views.rotations, np.stack([truth[k] for k in ((1, 0), (1, 0, 2), (1, 1), (1, 1, 2))]), atol=1e-6
    )
    assert len(bop.load_bop_views(root, 2, "test", crop_size=16).images) == 2  # the visib_fract 0 ones left out
    assert len(bop.load_bop_views(root, 2, "test", crop_size=16, min_visib_fract=0.0).images) == 4


def test_symmetries_come_from_models_info(bop_root):
    root, _ = bop_root
    info = {
        "1": {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
        "2": {"diameter": 120.0},
    }
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    objects = bop.load_bop_eval_objects(root, crop_size=16)
    assert objects[0].queries.symmetries.shape == (360, 3, 3) and objects[1].queries.symmetries is None


def test_eval_objects_take_references_from_train_and_queries_from_test(bop_root):
    root, truth = bop_root
    objects = bop.load_bop_eval_objects(root, crop_size=16)
    assert [o.name for o in objects] == ["obj_000001", "obj_000002"]
    assert isinstance(objects[0], EvalObject)
    assert len(objects[0].references.images) == 4 and len(objects[0].queries.images) == 3
    expected = crop_camera.box_crop_camera(np.reshape(K_FIXTURE, (3, 3)), _box(2, 2))[0].T @ truth["test"][(2, 2)]
    np.testing.assert_allclose(objects[1].queries.rotations[2], expected, atol=1e-6)


def test_bad_inputs(bop_root, tmp_path):
    root, _ = bop_root
    with pytest.raises(ValueError, match="obj_id"):
        bop.load_bop_views(root, 7, "train")
    with pytest.raises(ValueError, match="split folder"):
        bop.load_bop_views(root, 1, "val")
    (root / "test" / "000001" / "scene_gt_info.json").unlink()
    with pytest.raises(ValueError, match="scene_gt_info.json"):
        bop.load_bop_views(root, 1, "test")
    with pytest.raises(ValueError, match="detections"):
        bop.load_detections(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"scene_id": 1, "bbox": [0, 0, 1, 1]}]))
    with pytest.raises(ValueError, match="lacks"):
        bop.load_detections(bad)
