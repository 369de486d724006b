"""Square object crops around a box, shared by the real-dataset loaders (BOP, CO3D)."""

from __future__ import annotations

import cv2
import numpy as np


def square_box(box_xywh, margin: float = 0.1) -> tuple[int, int, int]:
    """The square ``(x0, y0, side)`` in pixels centred on ``box_xywh`` = [x, y, w, h].

    ``margin`` is added on each side as a fraction of the box, ``side = max(w, h) * (1 + 2 margin)``,
    as data_gen crops its renders (``--margin``), so real crops frame objects like the training
    views. Raises ValueError for a box without area.
    """
    x, y, w, h = (float(v) for v in box_xywh)
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0):
        raise ValueError(f"`box_xywh` must be a finite [x, y, w, h] with w, h > 0, got {list(box_xywh)}")
    if margin < 0:
        raise ValueError(f"`margin` must be >= 0, got {margin}")
    side = max(1, int(np.ceil(max(w, h) * (1.0 + 2.0 * margin))))
    x0 = int(round(x + w / 2.0 - side / 2.0))
    y0 = int(round(y + h / 2.0 - side / 2.0))
    return x0, y0, side


def crop_square(image: np.ndarray, box_xywh, size: int, margin: float = 0.1) -> np.ndarray:
    """Crops the square around ``box_xywh`` from ``image`` (H, W[, C]) and resizes it to ``size``.

    Parts of the square outside the image are black (zero). Shrinking uses area averaging,
    enlarging bilinear interpolation. Boolean images (masks) come back boolean (nearest).
    Returns (size, size[, C]) with the input's dtype.
    """
    image, is_bool = to_cv2_image(image)
    x0, y0, side = square_box(box_xywh, margin)
    height, width = image.shape[:2]
    region = np.zeros((side, side) + image.shape[2:], image.dtype)
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + side, width), min(y0 + side, height)
    if sx1 > sx0 and sy1 > sy0:
        region[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
    if is_bool:
        interpolation = cv2.INTER_NEAREST
    else:
        interpolation = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    return from_cv2_image(cv2.resize(region, (size, size), interpolation=interpolation), image.ndim, is_bool)


def to_cv2_image(image) -> tuple[np.ndarray, bool]:
    """``image`` (H, W[, C]) as cv2 resamples it (boolean masks as 0/255 uint8), and whether it was boolean."""
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"`image` must be (H, W) or (H, W, C), got shape {image.shape}")
    is_bool = image.dtype == np.bool_
    return (image.astype(np.uint8) * 255 if is_bool else image), is_bool


def from_cv2_image(out: np.ndarray, ndim: int, is_bool: bool) -> np.ndarray:
    """A cv2 result back in its input's form: the channel axis cv2 drops for C = 1, masks boolean."""
    if ndim == 3 and out.ndim == 2:
        out = out[..., None]
    return out > 127 if is_bool else out


def mask_box(mask: np.ndarray) -> list[float] | None:
    """Tight [x, y, w, h] box of a boolean mask (H, W), or None where the mask is empty."""
    ys, xs = np.nonzero(np.asarray(mask))
    if len(xs) == 0:
        return None
    return [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]
