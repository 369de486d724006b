"""The camera of an off-centre crop: labels into it, predictions out of it.

A crop cut around a box away from the principal point shows the object as a camera looking
along the ray through the crop centre would, not as the full-frame camera does. The model is
trained on centred views, so the rotation it can read from such a crop is the one in the
*crop camera*: the full-frame camera turned onto that ray.

Convention. ``d = normalise(K^-1 [u, v, 1])`` is the ray through the crop centre ``(u, v)``
(OpenCV pixels: pixel centres at integers, x right, y down). ``R_ray`` is the *roll-free*
rotation taking the optical axis ``z = (0, 0, 1)`` to ``d``: the smallest one, about the axis
``z x d``, so image "right" and "down" stay as close to the frame's as they can (no twist about
the ray). Its columns are the crop camera's axes in full-frame camera coordinates, so

    R_crop = R_ray^T @ R        (object-to-crop-camera; labels, references)
    R      = R_ray @ R_crop     (back to the full-frame camera; predictions)

Closed form, with ``k = 1 / (1 + d_z)``::

    R_ray = [[1 - k d_x^2, -k d_x d_y,  d_x],
             [-k d_x d_y,  1 - k d_y^2, d_y],
             [-d_x,        -d_y,        d_z]]

Crops. A plain window crop (``crops.crop_square``) lies in the frame's image plane, tilted
against the crop camera's by the ray's angle, so it matches the crop camera's view to first order
(LINEMOD-like, 13.5 deg off axis: 0.4 px on a 100 px crop, against 1-2 px for the uncorrected R; at
the corners of a 640x480 frame, 29 deg off axis, about 2 px), and frames the object by its
stretched frame box. :func:`perspective_crop` resamples the frame through the homography
``K_crop R_ray^T K^-1`` instead: the crop camera's own image, exact for a pinhole, with the ray and
the scale of :func:`box_crop_camera` (the box's edge midpoints carried into the crop camera), so
the object is framed there as data_gen frames its centred views. ``K_crop`` has focal length
``size / side`` and its principal point at the crop centre.

Geodesic errors are the same in either camera (both rotations move by the same ``R_ray``),
so an evaluation can stay in crop cameras throughout. An in-plane roll of a crop about its own
centre is a rotation about ``d``, i.e. ``inplane_rotation(a) @ R_crop`` in the crop camera: exact.
"""

from __future__ import annotations

import cv2
import numpy as np

from effgrot_jax.datasets.crops import (
    crop_square,
    from_cv2_image,
    square_box,
    to_cv2_image,
)

CORRECTIONS = ("warp", "rotate", "none")  # perspective crop + R_crop; window crop + R_crop; window crop + R


def ray_rotation(K, centre_uv) -> np.ndarray:
    """Roll-free ``R_ray`` (..., 3, 3) float64 taking the optical axis to the ray through
    ``centre_uv`` (..., 2) pixels, for intrinsics ``K`` (3, 3) or (..., 3, 3)."""
    K = np.asarray(K, np.float64)
    centre_uv = np.asarray(centre_uv, np.float64)
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"`K` must have shape (..., 3, 3), got {K.shape}")
    if centre_uv.shape[-1:] != (2,):
        raise ValueError(f"`centre_uv` must have shape (..., 2), got {centre_uv.shape}")
    homogeneous = np.concatenate([centre_uv, np.ones(centre_uv.shape[:-1] + (1,))], axis=-1)
    ray = np.einsum("...ij,...j->...i", np.linalg.inv(K), homogeneous)
    dx, dy, dz = np.moveaxis(ray / np.linalg.norm(ray, axis=-1, keepdims=True), -1, 0)
    k = 1.0 / (1.0 + dz)
    rows = [
        np.stack([1.0 - k * dx * dx, -k * dx * dy, dx], -1),
        np.stack([-k * dx * dy, 1.0 - k * dy * dy, dy], -1),
        np.stack([-dx, -dy, dz], -1),
    ]
    return np.stack(rows, -2)


def to_crop_camera(R, K, centre_uv) -> np.ndarray:
    """``R_ray^T @ R``: full-frame object-to-camera rotations (..., 3, 3) -> crop camera."""
    return np.swapaxes(ray_rotation(K, centre_uv), -1, -2) @ np.asarray(R, np.float64)


def from_crop_camera(R_crop, K, centre_uv) -> np.ndarray:
    """``R_ray @ R_crop``: crop-camera rotations (..., 3, 3) -> the full-frame camera."""
    return ray_rotation(K, centre_uv) @ np.asarray(R_crop, np.float64)


def square_crop_centre(box_xywh, margin: float = 0.1) -> np.ndarray:
    """Pixel ``(u, v)`` of the centre of the square crop ``crops.crop_square`` cuts around the box:
    the crop holds frame pixels ``x0 .. x0 + side - 1``, so its centre is ``x0 + (side - 1) / 2``."""
    x0, y0, side = square_box(box_xywh, margin)
    return np.array([x0 + (side - 1) / 2.0, y0 + (side - 1) / 2.0])


def box_crop_camera(K, box_xywh, margin: float = 0.1) -> tuple[np.ndarray, float]:
    """The crop camera of a box in a frame: ``R_ray`` (3, 3) and the side of its square crop as a
    length on the crop camera's image plane at unit focal length.

    The box is measured in the frame, where an object off the axis looks stretched (by up to
    15% at 30 degrees); the crop camera sees it unstretched. So the midpoints of the box's edges
    are carried into the crop camera: the ray is turned to their middle (twice, from the box
    centre's ray), and their spread times ``1 + 2 margin`` is the side, framing the object as
    data_gen frames its centred views.
    """
    x, y, w, h = (float(v) for v in box_xywh)
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0):
        raise ValueError(f"`box_xywh` must be a finite [x, y, w, h] with w, h > 0, got {list(box_xywh)}")
    cu, cv = x + (w - 1) / 2.0, y + (h - 1) / 2.0  # OpenCV pixel centres; the box's edges lie half a pixel out
    midpoints = np.array([[x - 0.5, cv, 1.0], [x + w - 0.5, cv, 1.0], [cu, y - 0.5, 1.0], [cu, y + h - 0.5, 1.0]])
    rays = midpoints @ np.linalg.inv(np.asarray(K, np.float64)).T
    R_ray = ray_rotation(K, [cu, cv])
    for _ in range(2):
        plane = rays @ R_ray  # the midpoints in crop-camera axes
        plane = plane[:, :2] / plane[:, 2:]
        centre = np.array([plane[:2, 0].mean(), plane[2:, 1].mean(), 1.0])
        direction = R_ray @ centre
        R_ray = ray_rotation(np.eye(3), direction[:2] / direction[2])
    plane = rays @ R_ray
    plane = plane[:, :2] / plane[:, 2:]
    extent = max(plane[1, 0] - plane[0, 0], plane[3, 1] - plane[2, 1])
    return R_ray, float(extent * (1.0 + 2.0 * margin))


def crop_homography(K, box_xywh, size: int, margin: float = 0.1) -> np.ndarray:
    """The homography (3, 3) from frame pixels to the pixels of the box's crop camera
    (:func:`box_crop_camera`; focal ``size / side``, principal point at the crop centre)."""
    R_ray, side = box_crop_camera(K, box_xywh, margin)
    focal = size / side
    K_crop = np.array([[focal, 0.0, (size - 1) / 2.0], [0.0, focal, (size - 1) / 2.0], [0.0, 0.0, 1.0]])
    return K_crop @ R_ray.T @ np.linalg.inv(np.asarray(K, np.float64))


def perspective_crop(image: np.ndarray, K, box_xywh, size: int, margin: float = 0.1) -> np.ndarray:
    """The crop camera's view (size, size[, C]) of the square around ``box_xywh`` in ``image`` (H, W[, C]).

    Resampled through :func:`crop_homography`: at the box's own resolution first, then area-averaged
    down to ``size`` (as ``crops.crop_square`` shrinks), so small crops do not alias. Outside the
    frame is black; boolean masks come back boolean (nearest).
    """
    image, is_bool = to_cv2_image(image)
    _, _, side = square_box(box_xywh, margin)
    work = max(size, side)
    H = crop_homography(K, box_xywh, work, margin)
    flags = cv2.INTER_NEAREST if is_bool else cv2.INTER_LINEAR
    out = cv2.warpPerspective(image, H, (work, work), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if work != size:
        out = cv2.resize(out, (size, size), interpolation=cv2.INTER_NEAREST if is_bool else cv2.INTER_AREA)
    return from_cv2_image(out, image.ndim, is_bool)


def cut_view(image: np.ndarray, box_xywh, size: int, margin: float, K, correction: str = "warp"):
    """One crop and its ``R_ray`` (3, 3), so that the crop's label is ``R_ray^T @ R``.

    ``correction``: ``warp`` (:func:`perspective_crop`, exact), ``rotate`` (window crop, label
    rotated: first order) or ``none`` (window crop, ``R_ray`` the identity: labels unchanged).
    """
    if correction not in CORRECTIONS:
        raise ValueError(f"`correction` must be one of {CORRECTIONS}, got {correction!r}")
    if correction == "warp":
        return perspective_crop(image, K, box_xywh, size, margin), box_crop_camera(K, box_xywh, margin)[0]
    crop = crop_square(image, box_xywh, size, margin)
    if correction == "none":
        return crop, np.eye(3)
    return crop, ray_rotation(K, square_crop_centre(box_xywh, margin))


def cut_views(frames, boxes_xywh, K, size: int, margin: float = 0.1, correction: str = "warp"):
    """Crops of N frames around their boxes: (crops (N, size, size, C), R_ray (N, 3, 3)).

    ``frames`` (N, H, W[, C]) (or a list of frames of different sizes), ``boxes_xywh`` (N, 4),
    ``K`` (3, 3) shared or (N, 3, 3) per frame. Labels go in as ``R_ray^T R``, predictions come
    out as ``R_ray @ R_crop``.
    """
    boxes = np.asarray(boxes_xywh, np.float64)
    K = np.asarray(K, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4 or len(boxes) != len(frames):
        raise ValueError(f"`boxes_xywh` must be (N, 4) with N = {len(frames)} frames, got {boxes.shape}")
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (len(boxes), 3, 3))
    if K.shape != (len(boxes), 3, 3):
        raise ValueError(f"`K` must be (3, 3) or ({len(boxes)}, 3, 3), got {K.shape}")
    cut = [cut_view(frame, box, size, margin, k, correction) for frame, box, k in zip(frames, boxes, K)]
    return np.stack([c[0] for c in cut]), np.stack([c[1] for c in cut])
