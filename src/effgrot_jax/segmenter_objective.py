"""The segmenter's training objective, shared by its training (train_segmenter.py) and its adaptation to one
object's references (adapt.adapt_segmenter): views as a detector crops them on backgrounds (:func:`batch`), the
per-pixel loss (:func:`loss_fn`) and the IoU it is measured by (:func:`iou`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from effgrot_jax import augment, segmenter

# The backgrounds and corruption of the shipped segmenter's training (configs/segmenter_machined.py, tested
# equal) without its clutter, which pastes the views of a training folder's objects.
SHIPPED_BACKGROUNDS = augment.BackgroundMix(
    black=0.1, plain=0.05, builtin=0.15, photo=0.4, photo_colour_prob=0.5, photo_grey_prob=0.3
)
SHIPPED_CORRUPTION = augment.Corruption(shift=0.1, scale=0.1, photometric=True, occluder_prob=0.2, clean_prob=0.1)


class Views(NamedTuple):
    images: np.ndarray  # (N, S, S, 3) uint8, object on black
    masks: np.ndarray  # (N, S, S) bool


def batch(
    views: Views,
    rng: np.random.Generator,
    size: int,
    corruption,
    source,
    grey_object_prob: float = 0.0,
    stub_prob: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``size`` random views as a detector crops them, each object first given thin rods at chance
    ``stub_prob`` (augment.add_stubs), then turned grey at chance ``grey_object_prob``: images
    (B, S, S, 3) float [0, 1], masks (B, S, S)."""
    index = rng.integers(len(views.images), size=size)
    objects, object_masks = augment.add_stubs(views.images[index], views.masks[index], rng, stub_prob)
    objects = augment.grey_objects(objects, rng, grey_object_prob)
    images, masks = augment.corrupt_views_and_masks(objects, object_masks, rng, corruption, source)
    return images.astype(np.float32) / 255.0, masks


THIN_PX = 5  # parts narrower than this many pixels are "thin" (:func:`thin_parts`)


def thin_parts(masks: jax.Array, width: int = THIN_PX) -> jax.Array:
    """(B, S, S) the foreground of ``masks`` (B, S, S) that an opening by a ``width`` px square
    removes: pins, rods and edges narrower than ``width`` (odd, so the opening does not shift). Beyond the
    crop counts as foreground, so a part cut by the crop's edge is thin only if it is thin inside."""
    if width % 2 == 0:
        raise ValueError(f"thin_parts needs an odd width, got {width}")
    window, strides = (1, width, width), (1, 1, 1)
    eroded = jax.lax.reduce_window(masks, jnp.inf, jax.lax.min, window, strides, "SAME")
    opened = jax.lax.reduce_window(eroded, -jnp.inf, jax.lax.max, window, strides, "SAME")
    return jnp.clip(masks - opened, 0.0, 1.0)


def loss_fn(widths, variables, images, masks, thin_weight: float = 0.0) -> jax.Array:
    """Binary cross-entropy plus Dice; with ``thin_weight`` the cross-entropy of :func:`thin_parts`'
    pixels counts ``1 + thin_weight`` times (normalised, so the loss stays on the same scale)."""
    logits = segmenter.logits(widths, variables, images)
    bce = optax.sigmoid_binary_cross_entropy(logits, masks)
    if thin_weight:  # a Python number: decided once, at tracing
        weights = 1.0 + thin_weight * thin_parts(masks)
        bce = (weights * bce).sum() / weights.sum()
    else:
        bce = bce.mean()
    p = jax.nn.sigmoid(logits)
    dice = 1.0 - (2.0 * (p * masks).sum((1, 2)) + 1.0) / (p.sum((1, 2)) + masks.sum((1, 2)) + 1.0)
    return bce + dice.mean()


def iou(probabilities: np.ndarray, masks: np.ndarray) -> float:
    """Mean over crops of the IoU of ``probabilities > 0.5`` with ``masks > 0.5``."""
    predicted, truth = probabilities > 0.5, masks > 0.5
    union = (predicted | truth).sum((1, 2))
    return float(np.mean(np.where(union > 0, (predicted & truth).sum((1, 2)) / np.maximum(union, 1), 1.0)))
