import jax
import numpy as np
import pytest

from data_gen.cameras import look_at
from effgrot_jax import rotations, viz


def test_viewpoint_is_the_camera_direction_in_object_coordinates():
    centres = np.array([[3.0, 0.0, 0.0], [0.0, -2.0, 0.5], [1.0, 1.0, 2.0]])
    R = look_at(centres, np.array([0.0, 0.0, 1.0]))
    expected = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    np.testing.assert_allclose(viz.viewpoints(R), expected, atol=1e-9)
    # A camera roll does not move the viewpoint.
    rolled = np.asarray(rotations.inplane_rotation(np.full(3, 0.7)), np.float64) @ R
    np.testing.assert_allclose(viz.viewpoints(rolled), expected, atol=1e-6)
    azimuth, elevation = viz.azimuth_elevation(expected)
    np.testing.assert_allclose(azimuth[:2], [0.0, -90.0], atol=1e-9)
    np.testing.assert_allclose(elevation[0], 0.0, atol=1e-9)
    assert elevation[2] == pytest.approx(np.degrees(np.arcsin(2 / np.sqrt(6))))


def test_plot_writes_a_png(tmp_path):
    R = np.asarray(rotations.random_rotations(jax.random.key(0), (12,)))
    path = viz.plot_viewing_sphere(R[:6], R[6:], R[6:][::-1], tmp_path / "fig" / "sphere.png", title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="same count"):
        viz.plot_viewing_sphere(R[:6], R[6:], R[7:], tmp_path / "x.png")


def test_prediction_check_adds_the_encoders_view_when_given(tmp_path):
    import cv2

    crops = np.random.default_rng(0).integers(0, 256, (4, 16, 16, 3), np.uint8)
    shown = [dict(crop=crops[0], R=np.eye(3), attention=np.array([0.5, 0.3, 0.2]), gt=None, name="q", trusted=True)]
    plain = cv2.imread(str(viz.plot_prediction_check(shown, crops[1:], tmp_path / "plain.png")))
    with_seen = cv2.imread(
        str(viz.plot_prediction_check([dict(shown[0], seen=crops[0])], crops[1:], tmp_path / "seen.png"))
    )
    assert with_seen.shape[0] == plain.shape[0] and with_seen.shape[1] > plain.shape[1]  # one more column
