"""In-plane rolls of views: the image turned about the crop centre and the rotation rolled to match
(paper 4.1, in-plane augmentation of the references)."""

from __future__ import annotations

import cv2
import numpy as np

from effgrot_jax import rotations

INPLANE_ANGLES_DEG = (-40.0, -20.0, 0.0, 20.0, 40.0)


def rotate_inplane(images: np.ndarray, view_rotations: np.ndarray, angle_deg: float):
    """Rolls views in-plane: images (V, S, S, 3) rotated by ``angle_deg`` about the crop centre
    (OpenCV's sense: positive is counter-clockwise on screen), rotations (V, 3, 3) to match.

    With image axes x right, y down, OpenCV's counter-clockwise turn by ``a`` moves image point
    offsets by the 2D rotation of ``-a``, which a camera roll ``inplane_rotation(-a) @ R`` gives.
    """
    images = np.asarray(images)
    size = images.shape[1]
    centre = ((size - 1) / 2.0, (size - 1) / 2.0)
    affine = cv2.getRotationMatrix2D(centre, float(angle_deg), 1.0)
    rotated = np.stack(
        [cv2.warpAffine(im, affine, (size, size), flags=cv2.INTER_LINEAR, borderValue=0) for im in images]
    )
    roll = np.asarray(rotations.inplane_rotation(np.deg2rad(-angle_deg)), np.float32)
    return rotated, (roll @ np.asarray(view_rotations, np.float32)).astype(np.float32)


def augment_inplane(images: np.ndarray, view_rotations: np.ndarray, angles_deg=INPLANE_ANGLES_DEG):
    """All in-plane rolls of the views: (V, S, S, 3), (V, 3, 3) -> (A * V, ...), angle-major."""
    rolled = [rotate_inplane(images, view_rotations, a) for a in angles_deg]
    return np.concatenate([r[0] for r in rolled]), np.concatenate([r[1] for r in rolled])
