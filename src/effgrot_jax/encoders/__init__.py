"""Frozen image encoders: images (B, H, W, 3) in [0, 1] -> latents (B, H/8, W/8, C).

`load_encoder('taef2')` finds and loads published weights (TAESD `.pth` files, diffusers safetensors);
`random_encoder(name, key)` builds one with PyTorch-default random weights; `encode(encoder, images)`
validates and encodes in batches.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jax
import numpy as np

from effgrot_jax.batching import map_in_chunks
from effgrot_jax.encoders import sdvae, taesd
from effgrot_jax.encoders.weights import WEIGHT_FILES, WeightsNotFoundError, resolve_weights, sha256_of
from effgrot_jax.state_dicts import load_state_dict
from effgrot_jax.validation import check_images

NAMES = tuple(WEIGHT_FILES)
DOWNSAMPLING = 8


class Encoder(NamedTuple):
    name: str
    params: Any
    apply: Callable  # (params, images (B, H, W, 3) in [0, 1]) -> (B, H/8, W/8, C); jitted, pure
    latent_channels: int
    fingerprint: str  # identifies the weights; the latent-cache key


def _check_name(name: str) -> None:
    if name not in NAMES:
        raise ValueError(f"`name` must be one of {list(NAMES)}, got {name!r}")


def _from_state_dict(name: str, state_dict) -> tuple[Any, Callable, int]:
    if name == "sdvae":
        return sdvae.params_from_state_dict(state_dict), sdvae.apply, sdvae.LATENT_CHANNELS
    channels, pool = taesd.infer_variant(state_dict)
    if (channels, pool) != taesd.VARIANTS[name]:
        raise ValueError(
            f"weights have {channels} latent channels (pool branch: {pool}), but {name!r} has "
            f"{taesd.VARIANTS[name][0]} (pool branch: {taesd.VARIANTS[name][1]}): wrong file for {name!r}?"
        )
    return taesd.params_from_state_dict(state_dict), taesd.apply, channels


def load_encoder(name: str = "taef2", path=None, download_missing: bool = True) -> Encoder:
    """Loads encoder `name` from `path` or wherever `resolve_weights` finds (or downloads) its file."""
    _check_name(name)
    path = resolve_weights(name, path, download_missing)
    params, apply, channels = _from_state_dict(name, load_state_dict(path))
    return Encoder(name, params, apply, channels, f"{name}-{sha256_of(path)[:12]}")


def random_encoder(name: str, key) -> Encoder:
    """Encoder `name` with PyTorch-default random weights; `key` is a jax PRNG key or an int seed."""
    _check_name(name)
    seed = key if isinstance(key, int) else "".join(f"{int(w):08x}" for w in np.ravel(jax.random.key_data(key)))
    key = jax.random.key(key) if isinstance(key, int) else key
    if name == "sdvae":
        return Encoder(name, sdvae.random_params(key), sdvae.apply, sdvae.LATENT_CHANNELS, f"{name}-random-{seed}")
    channels, pool = taesd.VARIANTS[name]
    return Encoder(name, taesd.random_params(key, channels, pool), taesd.apply, channels, f"{name}-random-{seed}")


def from_config(encoder_config, stale_path_ok: bool = False) -> Encoder:
    """The encoder a config's ``encoder`` section names (``name``, ``path``, ``random_init``).

    ``random_init``: the seed-0 random weights of that architecture (tests, benchmarks).
    ``stale_path_ok``: a ``path`` that no longer exists (a checkpoint trained on another machine)
    falls back to the usual lookup instead of raising.
    """
    if encoder_config.random_init:
        return random_encoder(encoder_config.name, 0)
    path = encoder_config.path
    if stale_path_ok and path and not Path(path).is_file():
        path = None
    return load_encoder(encoder_config.name, path)


@functools.partial(jax.jit, static_argnums=0)
def _apply(apply: Callable, params, images):
    return apply(params, images)


def resize_square(images: np.ndarray, size: int) -> np.ndarray:
    """Images (N, H, W, 3) -> (N, size, size, 3), area interpolation; returned as given if already that size."""
    if images.shape[1:3] == (size, size):
        return images
    return np.stack([cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA) for image in images])


def make_batched_encode(encoder: Encoder, batch_size: int = 64) -> Callable[[np.ndarray], np.ndarray]:
    """``encode(images (N, H, W, 3) float in [0, 1]) -> latents (N, H/8, W/8, C)`` numpy, jitted, in
    chunks of min(N, batch_size), the last one padded, so equal-sized inputs compile once."""
    if batch_size < 1:
        raise ValueError(f"`batch_size` must be >= 1, got {batch_size}")
    return lambda images: map_in_chunks(lambda chunk: _apply(encoder.apply, encoder.params, chunk), images, batch_size)


def encode(encoder: Encoder, images, batch_size: int = 64) -> np.ndarray:
    """images (B, H, W, 3), uint8 or float in [0, 1], H and W multiples of 8 -> latents (B, H/8, W/8, C) float32."""
    images = check_images(images)
    if images.shape[1] % DOWNSAMPLING or images.shape[2] % DOWNSAMPLING:
        raise ValueError(f"`images` height and width must be multiples of {DOWNSAMPLING}, got shape {images.shape}")
    return make_batched_encode(encoder, batch_size)(images)


__all__ = [
    "Encoder",
    "NAMES",
    "WeightsNotFoundError",
    "encode",
    "from_config",
    "load_encoder",
    "load_state_dict",
    "make_batched_encode",
    "random_encoder",
    "resolve_weights",
]
