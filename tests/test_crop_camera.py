"""The crop camera: an off-centre crop looks like a centred view under R_ray^T R, not under R."""

import numpy as np
import pytest
from conftest import _random_rotations_np

from effgrot_jax import crop_camera
from effgrot_jax.datasets.crops import square_box

K_LINEMOD = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
CROP = 64


def _mesh_points(rng) -> np.ndarray:
    """Vertices of an asymmetric object about 100 mm across (an elongated blob with a handle)."""
    body = rng.normal(size=(300, 3)) * [40.0, 20.0, 12.0]
    handle = rng.normal(size=(60, 3)) * 4.0 + [45.0, 15.0, 0.0]
    return np.concatenate([body, handle])


def _project(points, R, t, K) -> np.ndarray:
    """Pixels (N, 2) of points (N, 3) (or (N, 2) pixels through a homography with R = I, t = 0)."""
    if points.shape[1] == 2:
        points = np.c_[points, np.ones(len(points))]
    uv = (points @ R.T + t) @ K.T
    return uv[:, :2] / uv[:, 2:]


def _tight_box(points, R, t) -> list[float]:
    uv = _project(points, R, t, K_LINEMOD)
    lo, hi = uv.min(0).round(), uv.max(0).round()
    return [lo[0], lo[1], hi[0] - lo[0] + 1, hi[1] - lo[1] + 1]


def _centred_pixels(points, R, distance, focal):
    """What a camera looking straight at the object (rotation R, on the optical axis) shows in a crop
    of focal length ``focal`` pixels."""
    K_crop = np.array([[focal, 0, (CROP - 1) / 2], [0, focal, (CROP - 1) / 2], [0, 0, 1]])
    return _project(points, R, [0.0, 0.0, distance], K_crop)


def _shape_rms(a, b) -> float:
    """RMS pixel distance after aligning the centroids (the box centre need not be the object origin)."""
    return float(np.sqrt(np.mean(np.sum(((a - a.mean(0)) - (b - b.mean(0))) ** 2, axis=1))))


def _place(corner) -> np.ndarray:
    t = np.linalg.inv(K_LINEMOD) @ [corner[0], corner[1], 1.0]
    return t * 1000.0 / t[2]  # 1 m deep, projecting to `corner`


@pytest.mark.parametrize("corner", [(60, 60), (580, 60), (60, 420), (580, 420)])
def test_perspective_crop_is_the_crop_cameras_view_framed_like_a_centred_one(corner):
    rng = np.random.default_rng(0)
    points = _mesh_points(rng)
    exact, uncorrected, framing, frame_scaled = [], [], [], []
    for R in _random_rotations_np(rng, 5):
        t = _place(corner)
        box = _tight_box(points, R, t)
        uv = _project(points, R, t, K_LINEMOD)
        crop_uv = _project(
            uv, np.eye(3), 0.0, crop_camera.crop_homography(K_LINEMOD, box, CROP)
        )  # frame -> crop pixels
        R_ray, side = crop_camera.box_crop_camera(K_LINEMOD, box)
        focal = CROP / side
        R_crop = R_ray.T @ R
        exact.append(_shape_rms(crop_uv, _centred_pixels(points, R_crop, np.linalg.norm(t), focal)))
        uncorrected.append(_shape_rms(crop_uv, _centred_pixels(points, R, np.linalg.norm(t), focal)))
        # A centred camera's window crop (data_gen's framing): the object's extent over the crop side.
        centred = _project(points, R_crop, [0.0, 0.0, np.linalg.norm(t)], K_LINEMOD)
        centred_side = np.ptp(centred, axis=0).max() * 1.2
        framing.append(np.ptp(crop_uv, axis=0).max() / CROP / (np.ptp(centred, axis=0).max() / centred_side))
        # Scaled by the frame's box instead, the object comes out smaller: the box is stretched.
        _, _, side_px = square_box(box, 0.1)
        frame_scaled.append(framing[-1] * K_LINEMOD[0, 0] * side / side_px)
    assert max(exact) < 0.3, exact  # only the object origin's small offset from the crop axis remains
    assert min(uncorrected) > 1.0, uncorrected
    deviation, frame_deviation = np.abs(np.array(framing) - 1), np.abs(np.array(frame_scaled) - 1)
    assert deviation.mean() < 0.03 and deviation.max() < 0.07, framing  # edge midpoints: not the exact extremes
    assert frame_deviation.mean() > 2 * deviation.mean(), (framing, frame_scaled)


def test_window_crop_matches_the_crop_camera_to_first_order():
    """The issue's LINEMOD-like frame: box centre at (450, 300), 13.5 deg off axis."""
    rng = np.random.default_rng(0)
    points = _mesh_points(rng)
    rotated, uncorrected = [], []
    for R in _random_rotations_np(rng, 5):
        t = _place((450, 300))
        box = _tight_box(points, R, t)
        x0, y0, side = square_box(box, 0.1)
        crop_uv = (_project(points, R, t, K_LINEMOD) - [x0, y0] + 0.5) * CROP / side - 0.5
        R_crop = crop_camera.to_crop_camera(R, K_LINEMOD, crop_camera.square_crop_centre(box))
        focal = K_LINEMOD[0, 0] * CROP / side
        rotated.append(_shape_rms(crop_uv, _centred_pixels(points, R_crop, np.linalg.norm(t), focal)))
        uncorrected.append(_shape_rms(crop_uv, _centred_pixels(points, R, np.linalg.norm(t), focal)))
    assert max(rotated) < 0.6 and np.mean(uncorrected) > 2.5 * np.mean(rotated), (rotated, uncorrected)


def test_perspective_crop_moves_pixels_by_the_homography():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    image = np.zeros((480, 640, 3), np.uint8)
    box = [520, 20, 100, 80]  # near the top-right corner
    dot = np.array([560.0, 70.0])
    image[70, 560] = 255
    crop = crop_camera.perspective_crop(image, K, box, 120, margin=0.0)  # side 100: enlarged, bilinear
    expected = _project(dot[None], np.eye(3), 0.0, crop_camera.crop_homography(K, box, 120, margin=0.0))[0]
    ys, xs = np.nonzero(crop[..., 0])
    centroid = np.average(np.c_[xs, ys], axis=0, weights=crop[ys, xs, 0].astype(float))
    np.testing.assert_allclose(centroid, expected, atol=0.25)
    mask = crop_camera.perspective_crop(image[..., 0] > 0, K, box, 120, margin=0.0)
    assert mask.dtype == np.bool_ and mask.shape == (120, 120)


def test_ray_rotation_points_the_axis_along_the_ray_without_roll():
    centres = np.array([[325.2611, 242.04899], [600.0, 242.04899], [10.0, 470.0]])
    R_ray = crop_camera.ray_rotation(K_LINEMOD, centres)
    np.testing.assert_allclose(R_ray @ np.swapaxes(R_ray, 1, 2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R_ray), 1.0, atol=1e-12)
    np.testing.assert_allclose(R_ray[0], np.eye(3), atol=1e-12)  # at the principal point: no turn
    rays = np.linalg.solve(K_LINEMOD, np.c_[centres, np.ones(3)].T).T
    np.testing.assert_allclose(R_ray[:, :, 2], rays / np.linalg.norm(rays, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(R_ray[1, :, 1], [0.0, 1.0, 0.0], atol=1e-12)  # a horizontal turn keeps "down"
    R = _random_rotations_np(np.random.default_rng(1), 3)
    np.testing.assert_allclose(
        crop_camera.from_crop_camera(crop_camera.to_crop_camera(R, K_LINEMOD, centres), K_LINEMOD, centres),
        R,
        atol=1e-12,
    )


def test_square_crop_centre_is_the_middle_pixel_of_the_crop():
    np.testing.assert_allclose(crop_camera.square_crop_centre([10, 20, 30, 30], margin=0.0), [24.5, 34.5])
    with pytest.raises(ValueError, match="centre_uv"):
        crop_camera.ray_rotation(K_LINEMOD, [1.0, 2.0, 3.0])
