"""In-plane rolls of views: the image turned about the crop centre and the rotation rolled to match
(paper 4.1, in-plane augmentation of the references), and when to add them.

Rolled copies help where the queries are seen with camera roll the references lack, and cost
accuracy where nothing is rolled (experiments/RESULTS.md, "Session 11"). The references tell
which case a user is in: in a tabletop or turntable capture every camera is upright about one
object axis (seen from above or below alike); with cameras rolled about their own axis, as a
hand-held one is, they are not (:func:`roll_spread_deg`). The policies:

- ``"never"``: the references as given;
- ``"always"``: every reference also rolled by each of :data:`INPLANE_ANGLES_DEG`;
- ``"auto"``: ``"always"`` where the references' roll spread exceeds :data:`UPRIGHT_DEG`, else ``"never"``.
"""

from __future__ import annotations

import cv2
import numpy as np

from effgrot_jax import rotations

INPLANE_ANGLES_DEG = (-40.0, -20.0, 0.0, 20.0, 40.0)
POLICIES = ("never", "always", "auto")
# roll_spread_deg of FPS references: tabletop renders 0.0, the whole-sphere test sets (roll +-30 deg)
# 11-18 (experiments/RESULTS.md, "Session 11"); upright views rolled by up to +-5 deg about 1.4, as
# a hand-held camera meant to be upright gives.
UPRIGHT_DEG = 5.0


def roll_spread_deg(view_rotations) -> float:
    """How far views (K, 3, 3) are from all being upright about one object axis, degrees.

    A camera is upright about an object axis ``a`` when ``a`` lies in its y-z plane, i.e. is
    orthogonal to its x axis (``R[0]`` in object coordinates). So all are upright about one axis
    exactly when their x axes share a plane; this is the RMS angle of the x axes out of the
    plane that fits them best (0 for a tabletop capture, whatever its world frame).
    """
    x_axes = np.asarray(view_rotations, np.float64)[:, 0, :]  # (K, 3)
    smallest = np.linalg.eigvalsh(x_axes.T @ x_axes / len(x_axes))[0]
    return float(np.degrees(np.arcsin(np.sqrt(np.clip(smallest, 0.0, 1.0)))))


def check_policy(policy: str) -> None:
    """Raises ValueError unless ``policy`` is one of :data:`POLICIES`."""
    if policy not in POLICIES:
        raise ValueError(f"in-plane augmentation policy must be one of {POLICIES}, got {policy!r}")


def wants_rolls(policy: str, view_rotations) -> bool:
    """Whether ``policy`` (:data:`POLICIES`) adds rolled copies to references with rotations (K, 3, 3)."""
    check_policy(policy)
    return policy == "always" or (policy == "auto" and roll_spread_deg(view_rotations) > UPRIGHT_DEG)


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


def apply_policy(policy: str, images: np.ndarray, view_rotations: np.ndarray):
    """The references ``policy`` makes of views (V, S, S, 3), (V, 3, 3): as given, or with their rolls (:func:`augment_inplane`)."""
    return augment_inplane(images, view_rotations) if wants_rolls(policy, view_rotations) else (images, view_rotations)


def add_policy_argument(parser) -> None:
    """``--inplane-aug [POLICY]`` on an argparse parser: the flag alone is "always"; absent, None (the model's own)."""
    parser.add_argument(
        "--inplane-aug",
        nargs="?",
        const="always",
        default=None,
        choices=POLICIES,
        help="in-plane rolled references: never, always (the flag alone) or auto; default: the model's own policy",
    )
