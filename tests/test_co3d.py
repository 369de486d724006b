"""CO3D loader on a tiny fixture in CO3D v2's on-disk format, and the PyTorch3D -> OpenCV conversion."""

import gzip
import json
from pathlib import Path

import chex
import cv2
import numpy as np
import pytest
from conftest import _random_rotations_np

from effgrot_jax import crop_camera
from effgrot_jax.datasets import co3d

HEIGHT, WIDTH = 60, 80


def _p3d_pixels(X_world, R, T, focal, principal, fmt, height, width):
    """PyTorch3D's projection written from its documentation: row vectors, NDC with +x left, +y up."""
    X_cam = X_world @ R + T
    ndc = np.asarray(focal) * X_cam[:, :2] / X_cam[:, 2:] + np.asarray(principal)
    half = np.array([width / 2.0, height / 2.0])
    scale = half if fmt == "ndc_norm_image_bounds" else half.min()
    return half - ndc * scale  # pixel x grows right (NDC x left), pixel y grows down (NDC y up)


@pytest.mark.parametrize("fmt", ["ndc_norm_image_bounds", "ndc_isotropic"])
def test_conversion_projects_points_like_pytorch3d(fmt):
    rng = np.random.default_rng(0)
    R = _random_rotations_np(rng, 1)[0]
    T = np.array([0.1, -0.2, 5.0])
    viewpoint = {
        "R": R.tolist(),
        "T": T.tolist(),
        "focal_length": [2.1, 1.9],
        "principal_point": [0.05, -0.1],
        "intrinsics_format": fmt,
    }
    X = rng.uniform(-1, 1, (10, 3))
    R_cv, t_cv = co3d.pytorch3d_to_opencv(R, T)
    K = co3d.intrinsics_pixels(viewpoint, (HEIGHT, WIDTH))
    x = (X @ R_cv.T + t_cv) @ K.T
    np.testing.assert_allclose(
        x[:, :2] / x[:, 2:], _p3d_pixels(X, R, T, [2.1, 1.9], [0.05, -0.1], fmt, HEIGHT, WIDTH), atol=1e-9
    )
    np.testing.assert_allclose(R_cv @ R_cv.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R_cv) == pytest.approx(1.0)


def _jgz(path: Path, data) -> None:
    with gzip.open(path, "wt") as f:
        json.dump(data, f)


@pytest.fixture
def co3d_root(tmp_path):
    """Category 'apple': sequence 'seq_a' (3 frames) and 'seq_b' (2 frames, the second with an empty mask)."""
    root = tmp_path / "co3d"
    rng = np.random.default_rng(1)
    frames, truth = [], {}
    for seq, count in (("seq_a", 3), ("seq_b", 2)):
        (root / "apple" / seq / "images").mkdir(parents=True)
        (root / "apple" / seq / "masks").mkdir()
        R = _random_rotations_np(rng, count)
        for i in range(count):
            image = np.full((HEIGHT, WIDTH, 3), 30, np.uint8)
            mask = np.zeros((HEIGHT, WIDTH), np.uint8)
            if not (seq == "seq_b" and i == 1):
                x, y = 10 + 10 * i, 15
                image[y : y + 20, x : x + 30] = (250, 40, 40)
                mask[y : y + 20, x : x + 30] = 230  # foreground probability ~0.9
            image_path = f"apple/{seq}/images/frame{i + 1:06d}.jpg"
            mask_path = f"apple/{seq}/masks/frame{i + 1:06d}.png"
            cv2.imwrite(str(root / image_path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(root / mask_path), mask)
            truth[(seq, i)] = R[i]
            frames.append(
                {
                    "sequence_name": seq,
                    "frame_number": i,
                    "frame_timestamp": 0.1 * i,
                    "image": {"path": image_path, "size": [HEIGHT, WIDTH]},
                    "mask": {"path": mask_path, "mass": float(mask.sum() / 255)},
                    "viewpoint": {
                        "R": R[i].tolist(),
                        "T": [0.0, 0.0, 4.0],
                        "focal_length": [2.0, 2.0],
                        "principal_point": [0.0, 0.0],
                        "intrinsics_format": "ndc_isotropic",
                    },
                    "meta": {},
                }
            )
    frames.reverse()  # annotations need not be in frame order
    _jgz(root / "apple" / "frame_annotations.jgz", frames)
    _jgz(
        root / "apple" / "sequence_annotations.jgz",
        [
            {
                "sequence_name": s,
                "category": "apple",
                "video": {"path": f"apple/{s}/video.mp4", "length": 1.0},
                "viewpoint_quality_score": 1.0,
            }
            for s in ("seq_b", "seq_a")
        ],
    )
    return root, truth


def test_sequence_loads_as_object_views_in_opencv_convention(co3d_root):
    root, truth = co3d_root
    assert co3d.list_sequences(root, "apple") == ["seq_a", "seq_b"]
    views = co3d.load_co3d_sequence(root, "apple", "seq_a", crop_size=16, margin=0.0, correction="none")
    assert views.name == "apple/seq_a"
    chex.assert_shape(views.images, (3, 16, 16, 3))
    chex.assert_shape(views.masks, (3, 16, 16))
    expected = np.stack([np.diag([-1.0, -1.0, 1.0]) @ truth[("seq_a", i)].T for i in range(3)])
    np.testing.assert_allclose(views.rotations, expected, atol=1e-6)
    # Cropped by the mask box: the object fills the crop's middle rows.
    assert np.all(np.abs(views.images[:, 8, 8].astype(int) - (250, 40, 40)) < 30)
    assert views.masks[:, 4:12].all() and not views.masks[:, 0].any()


def test_off_centre_crops_are_labelled_in_their_crop_cameras(co3d_root):
    root, truth = co3d_root
    K = co3d.intrinsics_pixels(
        {"focal_length": [2.0, 2.0], "principal_point": [0.0, 0.0], "intrinsics_format": "ndc_isotropic"},
        (HEIGHT, WIDTH),
    )
    boxes = [[10 + 10 * i, 15, 30, 20] for i in range(3)]  # left of and above the principal point (40, 30)
    rays = np.stack([crop_camera.box_crop_camera(K, b)[0] for b in boxes])
    raw = np.stack([np.diag([-1.0, -1.0, 1.0]) @ truth[("seq_a", i)].T for i in range(3)])
    views = co3d.load_co3d_sequence(root, "apple", "seq_a", crop_size=16)
    np.testing.assert_allclose(views.rotations, np.swapaxes(rays, 1, 2) @ raw, atol=1e-5)
    assert np.degrees(np.arccos((np.trace(views.rotations[0].T @ raw[0]) - 1) / 2)) > 5.0  # a real correction
    assert np.all(np.abs(views.images[:, 8, 8].astype(int) - (250, 40, 40)) < 30)


def test_frames_with_empty_masks_are_left_out_and_max_frames_subsamples(co3d_root):
    root, truth = co3d_root
    views = co3d.load_co3d_sequence(root, "apple", "seq_b", crop_size=16)
    assert len(views.images) == 1
    sub = co3d.load_co3d_sequence(root, "apple", "seq_a", crop_size=16, max_frames=2, correction="none")
    np.testing.assert_allclose(sub.rotations[1], np.diag([-1.0, -1.0, 1.0]) @ truth[("seq_a", 2)].T, atol=1e-6)


def test_bad_inputs(co3d_root, tmp_path):
    root, _ = co3d_root
    with pytest.raises(ValueError, match="no frames"):
        co3d.load_co3d_sequence(root, "apple", "seq_zzz")
    with pytest.raises(ValueError, match="missing file"):
        co3d.list_sequences(root, "banana")
    with pytest.raises(ValueError, match="intrinsics_format"):
        co3d.intrinsics_pixels(
            {"focal_length": [1, 1], "principal_point": [0, 0], "intrinsics_format": "screen"}, (4, 4)
        )
    (root / "apple" / "seq_a" / "images" / "frame000002.jpg").unlink()
    with pytest.raises(ValueError, match="frame000002.jpg"):
        co3d.load_co3d_sequence(root, "apple", "seq_a")
