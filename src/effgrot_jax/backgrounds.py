"""Backgrounds behind masked object crops: built-in procedural ones, or random crops of image files.

Numpy/OpenCV only, randomness only through the ``np.random.Generator`` passed in; used by
data_gen (composited copies) and by the training pipeline (on-the-fly augmentation from the
stored masks).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")


def _colour(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0, 255, 3).astype(np.float32)


def _one_background(rng: np.random.Generator, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    a, b = _colour(rng), _colour(rng)
    kind = rng.integers(4)
    if kind == 0:  # linear gradient
        theta = rng.uniform(0, 2 * np.pi)
        w = np.cos(theta) * xx + np.sin(theta) * yy
        w = (w - w.min()) / max(float(np.ptp(w)), 1e-6)
    elif kind == 1:  # smooth noise
        coarse = rng.uniform(0, 1, (int(rng.integers(2, 9)),) * 2).astype(np.float32)
        w = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1)
    elif kind == 2:  # stripes
        theta = rng.uniform(0, np.pi)
        w = (np.sin(2 * np.pi * rng.uniform(1, 8) * (np.cos(theta) * xx + np.sin(theta) * yy)) > 0).astype(np.float32)
    else:  # checkers
        cells = rng.integers(2, 9)
        w = ((np.floor(xx * cells) + np.floor(yy * cells)) % 2).astype(np.float32)
    image = a * (1 - w[..., None]) + b * w[..., None]
    for _ in range(int(rng.integers(0, 6))):  # clutter: random shapes
        colour = tuple(float(c) for c in _colour(rng))
        centre = tuple(int(c) for c in rng.integers(0, size, 2))
        extent = int(rng.integers(max(1, size // 20), max(2, size // 4)))
        if rng.integers(2):
            cv2.circle(image, centre, extent, colour, -1)
        else:
            cv2.rectangle(image, centre, (centre[0] + extent, centre[1] + extent), colour, -1)
    image += rng.normal(0, rng.uniform(0, 12), image.shape).astype(np.float32)  # sensor-like noise
    return image.clip(0, 255).astype(np.uint8)


def builtin_backgrounds(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """``n`` procedural backgrounds (n, size, size, 3) uint8: gradients, noise, stripes, checkers, clutter."""
    if n < 0 or size < 1:
        raise ValueError(f"builtin_backgrounds: need n >= 0 and size >= 1, got n={n}, size={size}")
    if n == 0:
        return np.zeros((0, size, size, 3), np.uint8)
    return np.stack([_one_background(rng, size) for _ in range(n)])


def load_backgrounds(directory: str | Path, max_side: int = 512) -> list[np.ndarray]:
    """Every image under ``directory`` (recursively, hidden files skipped), as RGB uint8 (H, W, 3), longer side at most
    ``max_side`` (downscaled to bound memory). Sorted by path. Raises ValueError if none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"load_backgrounds: {directory} is not a folder")
    images = []
    found = (p for p in directory.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    for path in sorted(found):  # hidden files skipped: another process's files being written
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            continue  # unreadable file: not an image after all
        scale = max_side / max(image.shape[:2])
        if scale < 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    if not images:
        raise ValueError(f"load_backgrounds: no readable images ({', '.join(IMAGE_SUFFIXES)}) under {directory}")
    return images


def random_crops(rng: np.random.Generator, pool: list[np.ndarray], n: int, size: int) -> np.ndarray:
    """``n`` random square crops (n, size, size, 3) uint8 of images drawn from ``pool``.

    Each crop takes a random image, a random side between half and all of its shorter side,
    a random position and a random horizontal flip, resized to ``size``.
    """
    if not pool:
        raise ValueError("random_crops: `pool` is empty")
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        image = pool[int(rng.integers(len(pool)))]
        h, w = image.shape[:2]
        side = int(rng.integers(max(1, min(h, w) // 2), min(h, w) + 1))
        y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        crop = image[y0 : y0 + side, x0 : x0 + side]
        if rng.integers(2):
            crop = crop[:, ::-1]
        out[i] = cv2.resize(
            np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA if side >= size else cv2.INTER_LINEAR
        )
    return out


def composite(images: np.ndarray, masks: np.ndarray, backgrounds: np.ndarray) -> np.ndarray:
    """Objects over backgrounds: (V, S, S, 3) uint8 ``images`` where ``masks`` (V, S, S) is set
    (bool, or float alpha in [0, 1]), ``backgrounds`` (V, S, S, 3) uint8 elsewhere -> uint8."""
    images, masks, backgrounds = np.asarray(images), np.asarray(masks), np.asarray(backgrounds)
    if images.shape != backgrounds.shape or images.shape[:-1] != masks.shape or images.shape[-1] != 3:
        raise ValueError(
            f"composite: `images` {images.shape}, `masks` {masks.shape} and `backgrounds` "
            f"{backgrounds.shape} must be (V, S, S, 3), (V, S, S), (V, S, S, 3)"
        )
    alpha = masks.astype(np.float32)[..., None]
    if alpha.size and (alpha.min() < 0 or alpha.max() > 1):
        raise ValueError("composite: float `masks` must lie in [0, 1]")
    mixed = images.astype(np.float32) * alpha + backgrounds.astype(np.float32) * (1.0 - alpha)
    return np.round(mixed).clip(0, 255).astype(np.uint8)
