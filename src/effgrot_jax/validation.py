"""Checks at the API boundary: bad input raises a ValueError naming the argument, before tracing."""

from __future__ import annotations

import sys

import numpy as np


def check_images(images, name: str = "images", allow_uint8: bool = True) -> np.ndarray:
    """Validates a batch of RGB images (B, H, W, 3); returns float32 in [0, 1].

    uint8 input is scaled by 1/255; float input must already lie in [0, 1].
    """
    images = np.asarray(images)
    if images.ndim != 4:
        raise ValueError(f"`{name}` must have rank 4 (B, H, W, 3), got shape {images.shape}")
    if images.shape[-1] != 3:
        raise ValueError(f"`{name}` must have 3 (RGB) channels last, got shape {images.shape}")
    if images.shape[0] == 0:
        raise ValueError(f"`{name}` is empty (batch size 0)")
    if images.dtype == np.uint8:
        if not allow_uint8:
            raise ValueError(f"`{name}` must be float32 in [0, 1], got uint8")
        return images.astype(np.float32) / 255.0
    if not np.issubdtype(images.dtype, np.floating):
        raise ValueError(f"`{name}` must be uint8 or float in [0, 1], got dtype {images.dtype}")
    if not np.all(np.isfinite(images)):
        raise ValueError(f"`{name}` contains NaN or infinite values")
    lo, hi = float(images.min()), float(images.max())
    if lo < -1e-3 or hi > 1.0 + 1e-3:
        raise ValueError(f"`{name}` must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")
    return images.astype(np.float32)


def check_latents(latents, name: str = "latents") -> np.ndarray:
    """Validates latents (N, h, w, C): rank 4, non-empty, finite."""
    latents = np.asarray(latents)
    if latents.ndim != 4:
        raise ValueError(f"`{name}` must have rank 4 (N, h, w, C), got shape {latents.shape}")
    if latents.shape[0] == 0:
        raise ValueError(f"`{name}` is empty: at least one is needed")
    if not np.issubdtype(latents.dtype, np.floating):
        raise ValueError(f"`{name}` must be floating point, got dtype {latents.dtype}")
    if not np.all(np.isfinite(latents)):
        raise ValueError(f"`{name}` contains NaN or infinite values")
    return latents


def check_same_count(a, b, name_a: str, name_b: str) -> None:
    if len(a) != len(b):
        raise ValueError(f"`{name_a}` and `{name_b}` must have the same count, got {len(a)} and {len(b)}")


def parse_counts(text: str, name: str) -> list[int]:
    """``"16,32,64"`` -> [16, 32, 64] (a command-line option ``name``); ValueError naming it otherwise."""
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"`{name}` must be comma-separated integers, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise ValueError(f"`{name}` must hold positive integers, got {text!r}")
    return counts


def run_command(run, parse_args, argv=None):
    """``run(parse_args(argv))`` for a command line's ``main``: a ValueError (bad input) ends the
    program with ``error: <message>`` instead of a traceback."""
    try:
        return run(parse_args(argv))
    except ValueError as error:
        sys.exit(f"error: {error}")
