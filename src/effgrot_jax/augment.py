"""Views made to look like real detections: crop-box jitter, backgrounds, occluders, photometric noise.

Rendered crops are object-centred, on black, with a ground-truth box. A detector's crop is off by
several percent, lies on whatever is behind the object, and comes from a camera with its own
exposure, colour and blur. :func:`corrupt_views` turns one into the other; training applies it to
the cached variants of every view, evaluation to its query crops (``--query-jitter``) and
backgrounds (``--backgrounds``). Numpy/OpenCV only; randomness only through the Generator passed in.

The crop-box jitter keeps the rotation label: moving or resizing a crop by a few percent is not a
camera rotation (the perspective change it stands for is below a degree for these crops).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from effgrot_jax import backgrounds as bg
from effgrot_jax import photos
from effgrot_jax.datasets import renders

BackgroundSource = Callable[[np.random.Generator, int, int], np.ndarray]  # (rng, n, size) -> (n, size, size, 3) uint8


@dataclasses.dataclass(frozen=True)
class Corruption:
    """How far views are pushed from clean renders; every field 0 / False leaves the geometry alone.

    shift: the crop centre moves by up to ``shift`` x the crop side in x and y (uniform).
    scale: the crop side is multiplied by a factor in [1 - scale, 1 + scale].
    photometric: brightness, contrast, saturation and hue jitter, then mild blur and sensor noise.
    occluder_prob: chance of one random patch (colour or texture) over part of the object.
    clean_prob: chance that a view is left exactly as rendered (no jitter, background or noise),
        so the clean-render regime stays in the training mix.
    """

    shift: float = 0.1
    scale: float = 0.1
    photometric: bool = True
    occluder_prob: float = 0.0
    clean_prob: float = 0.0

    def __post_init__(self):
        probabilities_ok = 0 <= self.occluder_prob <= 1 and 0 <= self.clean_prob <= 1
        if not (0 <= self.shift <= 0.5 and 0 <= self.scale < 1 and probabilities_ok):
            raise ValueError(f"Corruption needs 0 <= shift <= 0.5, 0 <= scale < 1, 0 <= occluder_prob <= 1, got {self}")


NONE = Corruption(shift=0.0, scale=0.0, photometric=False, occluder_prob=0.0, clean_prob=0.0)


def jitter_crops(
    images: np.ndarray, masks: np.ndarray, rng: np.random.Generator, shift: float, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """Re-crops views with a jittered box: uint8 (V, S, S, 3), float masks (V, S, S) -> the same shapes.

    What the jittered box sees outside the stored crop is empty (mask 0), so the background
    composited afterwards fills it.
    """
    size = images.shape[1]
    centre = (size - 1) / 2.0
    out_images, out_masks = np.empty_like(images), np.empty_like(masks)
    for v in range(len(images)):
        factor = rng.uniform(1.0 - scale, 1.0 + scale)
        dx, dy = rng.uniform(-shift, shift, 2) * size
        # output pixel p shows input pixel centre + factor * (p - centre) + (dx, dy)
        affine = np.array([[factor, 0.0, centre * (1 - factor) + dx], [0.0, factor, centre * (1 - factor) + dy]])
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        out_images[v] = cv2.warpAffine(images[v], affine, (size, size), flags=flags, borderValue=0)
        out_masks[v] = cv2.warpAffine(masks[v], affine, (size, size), flags=flags, borderValue=0)
    return out_images, out_masks


def add_occluder(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One rectangle or ellipse (3-15% of the crop) over a random object pixel, in a random colour."""
    size = image.shape[0]
    ys, xs = np.nonzero(mask > 0.5)
    if len(ys) == 0:
        return image
    i = int(rng.integers(len(ys)))
    centre = (int(xs[i]), int(ys[i]))
    area = rng.uniform(0.03, 0.15) * size * size
    aspect = rng.uniform(0.4, 2.5)
    half_w, half_h = int(np.sqrt(area * aspect) / 2) + 1, int(np.sqrt(area / aspect) / 2) + 1
    colour = tuple(float(c) for c in rng.uniform(0, 255, 3))
    out = image.copy()
    if rng.integers(2):
        cv2.rectangle(
            out, (centre[0] - half_w, centre[1] - half_h), (centre[0] + half_w, centre[1] + half_h), colour, -1
        )
    else:
        cv2.ellipse(out, centre, (half_w, half_h), float(rng.uniform(0, 180)), 0, 360, colour, -1)
    return out


def photometric(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera-like changes of one uint8 (S, S, 3) image: exposure, contrast, colour, blur, noise."""
    x = image.astype(np.float32)
    x = (x - 128.0) * rng.uniform(0.7, 1.3) + 128.0 * rng.uniform(0.75, 1.25)  # contrast, brightness
    grey = x.mean(axis=-1, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.4)  # saturation
    x = x * rng.uniform(0.9, 1.1, 3)  # white balance
    x = x.clip(0, 255)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.0))
    if rng.random() < 0.5:
        x = x + rng.normal(0.0, rng.uniform(1.0, 6.0), x.shape)
    return np.round(x).clip(0, 255).astype(np.uint8)


def corrupt_views(
    images: np.ndarray,
    masks: np.ndarray | None,
    rng: np.random.Generator,
    corruption: Corruption,
    backgrounds: BackgroundSource | None,
) -> np.ndarray:
    """Views as a detector would crop them: uint8 (V, S, S, 3) and masks (V, S, S) -> uint8 (V, S, S, 3).

    Order: crop-box jitter, background (none: black, as rendered), occluder, photometric changes;
    with probability ``corruption.clean_prob`` a view is returned unchanged instead.
    Masks may be bool or float alpha; they are needed for jitter, backgrounds and occluders.
    """
    return corrupt_views_and_masks(images, masks, rng, corruption, backgrounds)[0]


def corrupt_views_and_masks(
    images: np.ndarray,
    masks: np.ndarray | None,
    rng: np.random.Generator,
    corruption: Corruption,
    backgrounds: BackgroundSource | None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`corrupt_views` and where the object lies in each returned view: float32 masks (V, S, S)
    in [0, 1], moved with the crop box (occluders do not change them)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"corrupt_views: `images` must be uint8 (V, S, S, 3), got {images.dtype} {images.shape}")
    needs_masks = (
        corruption.shift > 0 or corruption.scale > 0 or corruption.occluder_prob > 0 or backgrounds is not None
    )
    if masks is None:
        if needs_masks:
            raise ValueError(
                "corrupt_views: crop jitter, backgrounds and occluders need object masks; the views have none"
            )
        masks = np.ones(images.shape[:3], np.float32)
    masks = np.array(masks, np.float32)
    original, original_masks = images, masks.copy()
    if masks.shape != images.shape[:3]:
        raise ValueError(f"corrupt_views: `masks` {masks.shape} must be (V, S, S) for `images` {images.shape}")
    if corruption.shift > 0 or corruption.scale > 0:
        images, masks = jitter_crops(images, masks, rng, corruption.shift, corruption.scale)
    if backgrounds is not None:
        images = bg.composite(images, masks, backgrounds(rng, len(images), images.shape[1]))
    clean = rng.random(len(images)) < corruption.clean_prob
    out = np.empty_like(images)
    for v in range(len(images)):
        if clean[v]:
            out[v], masks[v] = original[v], original_masks[v]
            continue
        image = images[v]
        if rng.random() < corruption.occluder_prob:
            image = add_occluder(image, masks[v], rng)
        out[v] = photometric(image, rng) if corruption.photometric else image
    return out, masks


def paste_clutter(
    background: np.ndarray, images: np.ndarray, masks: np.ndarray, rng: np.random.Generator, count: int
) -> np.ndarray:
    """``count`` views drawn from ``images`` (N, S, S, 3) uint8 / ``masks`` (N, S, S) bool, each scaled
    by 0.6-1.3 and moved by up to 60% of the side, pasted over ``background`` (S, S, 3): the other
    objects a detector's box also holds."""
    size = background.shape[0]
    centre = (size - 1) / 2.0
    out = background
    for _ in range(count):
        j = int(rng.integers(len(images)))
        factor = rng.uniform(0.6, 1.3)
        dx, dy = rng.uniform(-0.6, 0.6, 2) * size
        # forward map: input pixel p lands at centre + factor * (p - centre) + (dx, dy)
        affine = np.array([[factor, 0.0, centre * (1 - factor) + dx], [0.0, factor, centre * (1 - factor) + dy]])
        image = cv2.warpAffine(images[j], affine, (size, size), flags=cv2.INTER_LINEAR, borderValue=0)
        mask = cv2.warpAffine(masks[j].astype(np.float32), affine, (size, size), flags=cv2.INTER_LINEAR)
        out = bg.composite(image[None], mask[None].clip(0, 1), out[None])[0]
    return out


def to_grey(image: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """A uint8 (..., 3) image as grey: its channel mean times ``gain``, clipped, in all three channels."""
    grey = (image.astype(np.float32).mean(axis=-1, keepdims=True) * gain).round().clip(0, 255)
    return np.repeat(grey, 3, axis=-1).astype(np.uint8)


def remix_colours(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A photo crop (S, S, 3) uint8 with its colour channels permuted, sometimes turned grey: new
    colourings of the few training photos."""
    out = image[..., rng.permutation(3)]
    if rng.random() < 0.25:
        out = to_grey(out)
    return np.ascontiguousarray(out)


def grey_objects(images: np.ndarray, rng: np.random.Generator, prob: float) -> np.ndarray:
    """Rendered views uint8 (V, S, S, 3) on black, each at chance ``prob`` turned a shaded grey (its
    channel mean times 0.8-1.6), as untextured real meshes render; the procedural objects are
    rarely grey. No draw at ``prob`` 0, so runs without it reproduce."""
    if not 0 <= prob <= 1:
        raise ValueError(f"grey_objects: `prob` must be in [0, 1], got {prob}")
    if prob == 0:
        return images
    out = images.copy()
    for v in np.flatnonzero(rng.random(len(images)) < prob):
        out[v] = to_grey(images[v], rng.uniform(0.8, 1.6))
    return out


def add_stubs(
    images: np.ndarray, masks: np.ndarray, rng: np.random.Generator, prob: float
) -> tuple[np.ndarray, np.ndarray]:
    """Views uint8 (V, S, S, 3) on black and masks (V, S, S), each at chance ``prob`` given 1-3 thin
    rods (2-5 px wide, 15-40% of the crop long) that start near the object's outline and point
    roughly outwards, in the object's mean colour shaded 0.7-1.3, and added to its mask. Real meshes
    have pins, handles and axles a few pixels wide, which the segmenter dropped on photos. No draw
    at ``prob`` 0, so runs without it reproduce."""
    if not 0 <= prob <= 1:
        raise ValueError(f"add_stubs: `prob` must be in [0, 1], got {prob}")
    if prob == 0:
        return images, masks
    size = images.shape[1]
    out_images, out_masks = images.copy(), masks.copy()
    for v in np.flatnonzero(rng.random(len(images)) < prob):
        inside = masks[v] > 0.5
        ys, xs = np.nonzero(inside)
        if len(ys) == 0:
            continue
        base = images[v][inside].astype(np.float32).mean(axis=0)
        mask = out_masks[v].astype(np.uint8)
        dy, dx = ys - ys.mean(), xs - xs.mean()
        radius = np.hypot(dy, dx)
        rim = np.flatnonzero(radius >= np.percentile(radius, 70))
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.choice(rim))  # near the outline, pointing roughly outwards: it sticks out
            angle = np.arctan2(dy[i], dx[i]) + rng.uniform(-0.8, 0.8)
            length = rng.uniform(0.15, 0.4) * size
            start = (int(xs[i]), int(ys[i]))
            end = (int(round(xs[i] + length * np.cos(angle))), int(round(ys[i] + length * np.sin(angle))))
            width = int(rng.integers(2, 6))
            colour = tuple(float(c) for c in (base * rng.uniform(0.7, 1.3)).clip(0, 255))
            cv2.line(out_images[v], start, end, colour, width)
            cv2.line(mask, start, end, 1, width)
        out_masks[v] = mask.astype(masks.dtype)
    return out_images, out_masks


@dataclasses.dataclass(frozen=True)
class BackgroundMix:
    """Each background drawn at random: black, one plain colour, built-in procedural, a photo crop,
    or clutter (one of the first four with 1-3 other objects' views pasted over it).

    Probabilities are relative weights; ``photos`` is a folder of images or the name of a split of
    :mod:`effgrot_jax.photos`, by default ``train``. ``clutter_views``: a data_gen
    folder whose views (all objects, all views) are the clutter; needed when ``clutter > 0``.
    ``photo_colour_prob``: chance that a photo crop's colours are remixed (:func:`remix_colours`).
    ``photo_grey_prob``: chance that a photo crop is then turned grey (grey photos behind grey
    untextured objects are where a segmenter trained without them fails).
    """

    black: float = 0.15
    plain: float = 0.1
    builtin: float = 0.2
    photo: float = 0.55
    photos: str | None = None
    clutter: float = 0.0
    clutter_views: str | None = None
    photo_colour_prob: float = 0.0
    photo_grey_prob: float = 0.0

    def photo_folder(self) -> Path:
        return photos.folder(self.photos if self.photos is not None else "train")

    def _clutter_pool(self) -> tuple[np.ndarray, np.ndarray]:
        if self.clutter_views is None:
            raise ValueError(
                "BackgroundMix: `clutter` > 0 needs `clutter_views`, a data_gen folder of objects to paste"
            )
        dataset = renders.open_renders(Path(self.clutter_views).expanduser())
        views = [dataset.load(name) for name in dataset.object_names()]
        return np.concatenate([v.images for v in views]), np.concatenate([v.masks for v in views])

    def source(self) -> BackgroundSource:
        weights = np.array([self.black, self.plain, self.builtin, self.photo, self.clutter], np.float64)
        probabilities_ok = 0 <= self.photo_colour_prob <= 1 and 0 <= self.photo_grey_prob <= 1
        if np.any(weights < 0) or weights.sum() <= 0 or not probabilities_ok:
            raise ValueError(
                "BackgroundMix weights must be >= 0 with a positive sum and 0 <= photo_colour_prob, "
                f"photo_grey_prob <= 1, got {self}"
            )
        pool = bg.load_backgrounds(self.photo_folder()) if self.photo > 0 else []
        clutter_images, clutter_masks = self._clutter_pool() if self.clutter > 0 else (None, None)
        probabilities = weights / weights.sum()
        base_weights = weights[:4] if weights[:4].sum() > 0 else np.array([1.0, 0, 0, 0])
        base_probabilities = base_weights / base_weights.sum()

        def draw_one(rng: np.random.Generator, kind: int, size: int) -> np.ndarray:
            if kind == 0:
                return np.zeros((size, size, 3), np.uint8)
            if kind == 1:
                return np.broadcast_to(rng.integers(0, 256, 3, dtype=np.uint8), (size, size, 3)).copy()
            if kind == 2:
                return bg.builtin_backgrounds(rng, 1, size)[0]
            if kind == 3:
                crop = bg.random_crops(rng, pool, 1, size)[0]
                # no draw at probability 0, so caches made before this option reproduce
                remix = self.photo_colour_prob > 0 and rng.random() < self.photo_colour_prob
                crop = remix_colours(crop, rng) if remix else crop
                grey = self.photo_grey_prob > 0 and rng.random() < self.photo_grey_prob
                return to_grey(crop) if grey else crop
            base = draw_one(rng, int(rng.choice(4, p=base_probabilities)), size)
            return paste_clutter(base, clutter_images, clutter_masks, rng, int(rng.integers(1, 4)))

        def draw(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
            kinds = rng.choice(5, size=n, p=probabilities)
            out = np.zeros((n, size, size, 3), np.uint8)
            for i, kind in enumerate(kinds):
                out[i] = draw_one(rng, int(kind), size)
            return out

        return draw


def detector_views(
    objects, backgrounds: str | Path, query_jitter: float, seed: int, references_on_black: bool = False
) -> list:
    """Evaluation views as a detector would give them: every view of every object put on a random
    crop of a photo from ``backgrounds``; the views' query copies (``query_images``) also cropped
    with a box shifted and scaled by up to ``query_jitter``. References keep the ground-truth box;
    with ``references_on_black`` they keep their own black background too (references rendered
    from a mesh, as ``onboard --mesh`` makes them), and the queries are the same as without.

    ``objects``: ObjectViews with masks. Deterministic in ``seed`` and the objects' order.
    """
    pool = bg.load_backgrounds(backgrounds)
    source = lambda rng, n, size: bg.random_crops(rng, pool, n, size)  # noqa: E731
    jitter = Corruption(shift=query_jitter, scale=query_jitter, photometric=False)
    out = []
    for number, obj in enumerate(objects):
        if obj.masks is None:
            raise ValueError(f"detector_views: object {obj.name!r} has no masks to composite with")
        rng = np.random.default_rng([seed, number])
        references = corrupt_views(obj.images, obj.masks, rng, NONE, source)  # drawn either way: same queries
        queries = corrupt_views(obj.images, obj.masks, rng, jitter, source)
        out.append(obj._replace(images=obj.images if references_on_black else references, query_images=queries))
    return out
