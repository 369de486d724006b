"""A small foreground segmenter: which pixels of an object crop belong to the object.

The rotation nets read shape best on black, where they were trained longest; a crop from a real
scene has whatever lay behind the object. :func:`remove_background` multiplies each crop by its
predicted foreground probability, so the encoder sees the object on black. Trained on procedural
renders composited on photos, built-in backgrounds and clutter (``python -m
effgrot_jax.train_segmenter``); the crop's centre is the object, the rest is background.

    widths = (16, 32, 64, 64)
    variables = segmenter.init_variables(jax.random.key(0), widths)
    probabilities = segmenter.foreground(widths, variables, images)   # (B, S, S, 3) in [0, 1] -> (B, S, S)
    on_black = segmenter.remove_background(widths, variables, images)  # (B, S, S, 3)
    centred = segmenter.centre_foreground(on_black, probabilities)    # foreground's centroid centred

    seg = segmenter.Segmenter(widths, variables)
    segmenter.save(folder, seg); seg = segmenter.load(folder)
    encoder = segmenter.in_front_of(encoder, seg)  # an encoders.Encoder that removes the background first
    query_encoder = segmenter.in_front_of(encoder, segmenter.for_queries(seg))  # at the query_* settings

Pure functions of (widths, variables, images); jittable. Sides must be multiples of
``2 ** (len(widths) - 1)``.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from safetensors import numpy as safetensors_numpy

from effgrot_jax import encoders
from effgrot_jax.files import write_safetensors_atomic, write_text_atomic

WEIGHTS, METADATA = "segmenter.safetensors", "segmenter.json"


class Segmenter(NamedTuple):
    widths: tuple[int, ...]  # channels per U-Net level
    variables: dict
    recentre: bool = True  # also move each crop so its foreground's centroid is centred
    symmetries: int = 1  # average the foreground over this many of the square's symmetries (foreground)
    query_symmetries: int | None = None  # queries at this many instead (None: as the references)
    mask_power: float = 1.0  # crops times foreground ** this (above 1: background fades faster)
    query_mask_power: float | None = None  # queries at this power instead (None: as the references)


def _coordinates(batch: int, size: int) -> jax.Array:
    """(B, S, S, 3): x and y in [-1, 1] and the distance from the centre; where the object is expected."""
    axis = jnp.linspace(-1.0, 1.0, size)
    yy, xx = jnp.meshgrid(axis, axis, indexing="ij")
    grid = jnp.stack([xx, yy, jnp.sqrt(xx**2 + yy**2)], axis=-1)
    return jnp.broadcast_to(grid, (batch, size, size, 3))


class _ConvBlock(nn.Module):
    width: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(2):
            x = nn.Conv(self.width, (3, 3))(x)
            x = nn.GroupNorm(num_groups=min(8, self.width))(x)
            x = nn.gelu(x)
        return x


class UNet(nn.Module):
    """images (B, S, S, 3) in [0, 1] -> foreground logits (B, S, S). One level per width."""

    widths: Sequence[int]

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        batch, size = images.shape[0], images.shape[1]
        x = jnp.concatenate([images * 2.0 - 1.0, _coordinates(batch, size)], axis=-1)
        skips = []
        for level, width in enumerate(self.widths):
            if level:
                x = nn.max_pool(x, (2, 2), (2, 2))
            x = _ConvBlock(width)(x)
            skips.append(x)
        for width, skip in zip(reversed(self.widths[:-1]), reversed(skips[:-1]), strict=True):
            x = jax.image.resize(x, (batch, *skip.shape[1:3], x.shape[-1]), "bilinear")
            x = _ConvBlock(width)(jnp.concatenate([x, skip], axis=-1))
        return nn.Conv(1, (1, 1))(x)[..., 0]


def check_widths(widths: Sequence[int], size: int) -> None:
    """Raises ValueError unless ``widths`` are positive and ``size`` halves cleanly at every level."""
    if not widths or any(w < 1 for w in widths):
        raise ValueError(f"segmenter `widths` must be positive ints, got {tuple(widths)}")
    if size % (2 ** (len(widths) - 1)):
        raise ValueError(
            f"segmenter: crop side {size} must be a multiple of {2 ** (len(widths) - 1)} for widths {widths}"
        )


def init_variables(key: jax.Array, widths: Sequence[int], size: int = 64) -> dict:
    check_widths(widths, size)
    return UNet(tuple(widths)).init(key, jnp.zeros((1, size, size, 3), jnp.float32))


def logits(widths: Sequence[int], variables: dict, images: jax.Array) -> jax.Array:
    """images (B, S, S, 3) float in [0, 1] -> foreground logits (B, S, S)."""
    return UNet(tuple(widths)).apply(variables, images)


SYMMETRIES = (1, 2, 4, 8)  # identity; + left-right flip; + up-down flip and half turn; + the transposed four


def _transform(x: jax.Array, k: int) -> jax.Array:
    """The k-th (0-7) symmetry of the square on axes 1 and 2: transpose if k & 4, then flips by k & 1, k & 2."""
    x = jnp.swapaxes(x, 1, 2) if k & 4 else x
    x = x[:, :, ::-1] if k & 1 else x
    return x[:, ::-1] if k & 2 else x


def _untransform(x: jax.Array, k: int) -> jax.Array:
    x = x[:, ::-1] if k & 2 else x
    x = x[:, :, ::-1] if k & 1 else x
    return jnp.swapaxes(x, 1, 2) if k & 4 else x


def check_symmetries(symmetries: int) -> None:
    if symmetries not in SYMMETRIES:
        raise ValueError(f"segmenter `symmetries` must be one of {SYMMETRIES}, got {symmetries}")


def foreground(widths: Sequence[int], variables: dict, images: jax.Array, symmetries: int = 1) -> jax.Array:
    """images (B, S, S, 3) float in [0, 1] -> foreground probabilities (B, S, S), averaged over the
    first ``symmetries`` of the square's flips and turns (each view mapped back): the segmenter
    sees the crop ``symmetries`` times, and its errors that are not symmetric average out."""
    check_symmetries(symmetries)
    batch = images.shape[0]
    seen = jnp.concatenate([_transform(images, k) for k in range(symmetries)])
    probabilities = jax.nn.sigmoid(logits(widths, variables, seen))
    return sum(_untransform(probabilities[k * batch : (k + 1) * batch], k) for k in range(symmetries)) / symmetries


def check_mask_power(power, name: str = "mask_power") -> float:
    """``power`` as a float; ValueError naming the setting ``name`` unless it is a positive number."""
    try:
        value = float(power)
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"segmenter `{name}` must be a positive number, got {power!r}")
    return value


def for_queries(seg: Segmenter) -> Segmenter:
    """The segmenter queries go through: ``seg`` at ``seg.query_symmetries`` and ``seg.query_mask_power``
    where set. References are encoded once, at onboarding, so they can afford more symmetries than a
    query on its hot path; a query's crop is a detector's, with more background in it than a render's."""
    changes = {}
    if seg.query_symmetries is not None:
        changes["symmetries"] = seg.query_symmetries
    if seg.query_mask_power is not None:
        changes["mask_power"] = seg.query_mask_power
    return seg._replace(**changes, query_symmetries=None, query_mask_power=None) if changes else seg


def queries_apart(seg: Segmenter) -> bool:
    """Whether queries go through the segmenter with other settings than references (:func:`for_queries`)."""
    queries = for_queries(seg)
    return (queries.symmetries, queries.mask_power) != (seg.symmetries, seg.mask_power)


def remove_background(widths: Sequence[int], variables: dict, images: jax.Array) -> jax.Array:
    """images (B, S, S, 3) float in [0, 1] -> the same, each pixel scaled by its foreground probability."""
    return images * foreground(widths, variables, images)[..., None]


def _shift(image: jax.Array, dy: jax.Array, dx: jax.Array) -> jax.Array:
    """(S, S, C) moved by (dy, dx) pixels, bilinear, zeros where nothing was."""
    yy, xx = jnp.meshgrid(jnp.arange(image.shape[0]), jnp.arange(image.shape[1]), indexing="ij")
    coordinates = [yy - dy, xx - dx]
    channels = [jax.scipy.ndimage.map_coordinates(image[..., c], coordinates, order=1) for c in range(image.shape[-1])]
    return jnp.stack(channels, axis=-1)


def centre_foreground(images: jax.Array, probabilities: jax.Array) -> jax.Array:
    """images (B, S, S, C) moved so the centroid of ``probabilities > 0.5`` (B, S, S) is the crop's
    centre (left as they are where nothing is foreground). A detector's box is off by several
    percent; the rendered crops the nets learnt from are centred on the object. (The centroid
    moved the crops of experiments/RESULTS.md's session-8 measurement better than the box centre.)"""
    size = images.shape[1]
    weights = (probabilities > 0.5).astype(images.dtype)
    total = weights.sum((1, 2))
    index = jnp.arange(size, dtype=images.dtype)
    middle = (size - 1) / 2.0
    cy = jnp.where(total > 0, (weights.sum(2) * index).sum(-1) / jnp.maximum(total, 1.0), middle)
    cx = jnp.where(total > 0, (weights.sum(1) * index).sum(-1) / jnp.maximum(total, 1.0), middle)
    return jax.vmap(_shift)(images, middle - cy, middle - cx)


def prepare(seg: Segmenter, images: jax.Array) -> jax.Array:
    """What the encoder gets: images (B, S, S, 3) in [0, 1] times foreground ** ``seg.mask_power`` (on
    black), centred if ``seg.recentre`` (on the foreground's ``> 0.5`` whatever the power)."""
    probabilities = foreground(tuple(seg.widths), seg.variables, images, seg.symmetries)
    mask = probabilities if seg.mask_power == 1 else jnp.power(probabilities, seg.mask_power)
    on_black = images * mask[..., None]
    return centre_foreground(on_black, probabilities) if seg.recentre else on_black


def save(directory, seg: Segmenter) -> Path:
    """Writes ``segmenter.safetensors`` and ``segmenter.json`` (widths) into ``directory``; returns it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    flat = traverse_util.flatten_dict(jax.device_get(seg.variables), sep="/")
    write_safetensors_atomic(directory / WEIGHTS, flat)
    meta = {"widths": list(seg.widths), "recentre": seg.recentre, "symmetries": seg.symmetries}
    if seg.query_symmetries is not None:
        meta["query_symmetries"] = seg.query_symmetries
    if seg.mask_power != 1:
        meta["mask_power"] = seg.mask_power
    if seg.query_mask_power is not None:
        meta["query_mask_power"] = seg.query_mask_power
    write_text_atomic(directory / METADATA, json.dumps(meta))
    return directory


def exists(directory) -> bool:
    return (Path(directory) / METADATA).is_file()


def load(directory) -> Segmenter:
    """The segmenter of a folder written by :func:`save`."""
    directory = Path(directory)
    if not exists(directory):
        raise ValueError(f"segmenter.load: no {METADATA} in {directory}")
    meta = json.loads((directory / METADATA).read_text())
    flat = safetensors_numpy.load_file(directory / WEIGHTS)
    variables = traverse_util.unflatten_dict({k: jnp.asarray(v) for k, v in flat.items()}, sep="/")
    symmetries, query_symmetries = int(meta.get("symmetries", 1)), meta.get("query_symmetries")
    check_symmetries(symmetries)
    if query_symmetries is not None:
        check_symmetries(query_symmetries)
    recentre = bool(meta.get("recentre", True))
    mask_power = check_mask_power(meta.get("mask_power", 1.0))
    query_mask_power = meta.get("query_mask_power")
    if query_mask_power is not None:
        query_mask_power = check_mask_power(query_mask_power, "query_mask_power")
    return Segmenter(
        tuple(meta["widths"]), variables, recentre, symmetries, query_symmetries, mask_power, query_mask_power
    )


def settings_of(seg: Segmenter) -> Segmenter:
    """``seg`` without its variables (None), its settings normalised: hashable, a static argument for jit;
    ``settings_of(seg)._replace(variables=v)`` prepares crops as ``seg`` with variables ``v``."""
    return seg._replace(
        widths=tuple(seg.widths),
        variables=None,
        recentre=bool(seg.recentre),
        symmetries=int(seg.symmetries),
        mask_power=float(seg.mask_power),
    )


def _segment_then_encode(encoder_apply: Callable, settings: Segmenter, params, images):
    segmenter_variables, encoder_params = params
    return encoder_apply(encoder_params, prepare(settings._replace(variables=segmenter_variables), images))


def in_front_of(encoder: encoders.Encoder, seg: Segmenter) -> encoders.Encoder:
    """``encoder`` applied to :func:`prepare`'d crops; the same latent shapes.
    Its fingerprint marks the segmenter, so latent caches of the two never mix."""
    check_mask_power(seg.mask_power)
    apply = functools.partial(_segment_then_encode, encoder.apply, settings_of(seg))
    settings = [bytes([seg.recentre])] + ([bytes([seg.symmetries])] if seg.symmetries != 1 else [])  # old keys kept
    settings += [np.float64(seg.mask_power).tobytes()] if seg.mask_power != 1 else []
    digest = hashlib.sha256(
        b"".join(settings + [np.asarray(x).tobytes() for x in jax.tree.leaves(seg.variables)])
    ).hexdigest()
    return encoder._replace(
        params=(seg.variables, encoder.params), apply=apply, fingerprint=f"{encoder.fingerprint}+seg-{digest[:12]}"
    )
