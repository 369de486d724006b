"""Camera conventions: every converter checked by projecting points in that tool's own terms."""

import numpy as np
import pytest

from effgrot_jax import conventions, rotations

FX, FY, CX, CY = 500.0, 480.0, 320.0, 240.0


def _pixels_opencv(R, t, points):
    cam = points @ R.T + t
    return np.stack([FX * cam[:, 0] / cam[:, 2] + CX, FY * cam[:, 1] / cam[:, 2] + CY], -1)


def _pixels_opengl_camera(cam):  # OpenGL camera axes: x right, y up, looking down -z
    depth = -cam[:, 2]
    return np.stack([FX * cam[:, 0] / depth + CX, CY - FY * cam[:, 1] / depth], -1)


def _pixels(convention, R, t, points):
    """Pixels of object points (N, 3) under a pose written the way ``convention`` writes it."""
    if convention == "opengl":  # model-view: x_cam = R x + t
        return _pixels_opengl_camera(points @ R.T + t)
    if convention == "blender":  # camera-to-world rotation R, camera centre t
        return _pixels_opengl_camera((points - t) @ R)
    if convention == "pytorch3d":  # row vectors X_view = X_world @ R + T; view axes x left, y up
        view = points @ R + t
        return np.stack([CX - FX * view[:, 0] / view[:, 2], CY - FY * view[:, 1] / view[:, 2]], -1)
    if convention == "colmap":  # images.txt: world-to-camera quaternion, OpenCV axes
        R = conventions.quaternion_to_matrix(conventions.matrix_to_quaternion(R))
    return _pixels_opencv(R, t, points)


@pytest.fixture
def scene():
    rng = np.random.default_rng(0)
    R = conventions.quaternion_to_matrix(rng.normal(size=(5, 4)))  # exactly orthogonal in float64
    points = rng.uniform(-1.0, 1.0, (20, 3))
    t = np.array([0.3, -0.2, 6.0])
    return R, t, points


@pytest.mark.parametrize("convention", conventions.CONVENTIONS)
def test_project_points_both_ways(scene, convention):
    Rs, t, points = scene
    for R in Rs:
        expected = _pixels_opencv(R, t, points)
        R_c, t_c = conventions.from_opencv_pose(R, t, convention)
        np.testing.assert_allclose(_pixels(convention, R_c, t_c, points), expected, atol=1e-6)
        R_back, t_back = conventions.to_opencv_pose(R_c, t_c, convention)
        np.testing.assert_allclose(R_back, R, atol=1e-12)
        np.testing.assert_allclose(t_back, t, atol=1e-12)
        np.testing.assert_allclose(
            conventions.to_opencv(conventions.from_opencv(R, convention), convention), R, atol=1e-12
        )
    # The other way: a pose made in the tool's own convention projects the same after conversion.
    R_tool, t_tool = conventions.from_opencv_pose(Rs[0], t, convention)
    R_cv, t_cv = conventions.to_opencv_pose(R_tool, t_tool, convention)
    np.testing.assert_allclose(
        _pixels_opencv(R_cv, t_cv, points), _pixels(convention, R_tool, t_tool, points), atol=1e-6
    )


def _up_and_right(R_cv, t_cv):
    """(pixel of object +z minus centre pixel, pixel of object +x minus centre pixel)."""
    uv = _pixels_opencv(R_cv, t_cv, np.array([[0.0, 0, 0], [0, 0, 1], [1, 0, 0]]))
    return uv[1] - uv[0], uv[2] - uv[0]


def test_known_cameras_of_each_tool():
    # Blender: camera at (0, -5, 0), rotation_euler (90, 0, 0): the front view, object z up, x right.
    R_bl = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    up, right = _up_and_right(*conventions.to_opencv_pose(R_bl, [0.0, -5.0, 0.0], "blender"))
    assert up[1] < -10 and abs(up[0]) < 1e-6 and right[0] > 10 and abs(right[1]) < 1e-6
    # PyTorch3D: look_at_view_transform(5, 0, 0) gives R = diag(-1, 1, -1), T = (0, 0, 5): camera on
    # +z looking at the origin with y up, so object y is up and object x is right in the image.
    R_cv, t_cv = conventions.to_opencv_pose(np.diag([-1.0, 1, -1]), [0.0, 0, 5], "pytorch3d")
    uv = _pixels_opencv(R_cv, t_cv, np.array([[0.0, 0, 0], [0, 1, 0], [1, 0, 0]]))
    assert uv[1, 1] < uv[0, 1] - 10 and uv[2, 0] > uv[0, 0] + 10
    # OpenGL gluLookAt(eye=(0, 0, 5), centre=0, up=y): model-view R = I, t = (0, 0, -5); same picture.
    R_cv, t_cv = conventions.to_opencv_pose(np.eye(3), [0.0, 0, -5], "opengl")
    np.testing.assert_allclose(_pixels_opencv(R_cv, t_cv, np.array([[0.0, 1, 0], [1, 0, 0]])), uv[1:], atol=1e-9)


def test_quaternions_round_trip_and_match_the_project():
    R = conventions.quaternion_to_matrix(np.random.default_rng(2).normal(size=(200, 4)))
    R[0], R[1] = np.eye(3), np.diag([1.0, -1, -1])  # angle 0 and angle 180 (w = 0)
    q = conventions.matrix_to_quaternion(R)
    assert q.shape == (200, 4) and np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(conventions.quaternion_to_matrix(q), R, atol=1e-9)
    np.testing.assert_allclose(np.asarray(rotations.quaternion_to_matrix(q.astype(np.float32))), R, atol=1e-6)
    np.testing.assert_allclose(q[0], [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.abs(q[1]), [0, 1, 0, 0], atol=1e-12)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="convention"):
        conventions.from_opencv(np.eye(3), "unity")
    with pytest.raises(ValueError, match="non-zero"):
        conventions.quaternion_to_matrix([0.0, 0, 0, 0])
