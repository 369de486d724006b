"""The record every dataset loader yields."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ObjectViews(NamedTuple):
    """All views of one object.

    ``images`` (V, S, S, 3) uint8 RGB; ``rotations`` (V, 3, 3) float32 object-to-camera rotations
    in OpenCV camera axes (BOP's ``cam_R_m2c``; for crops cut out of full frames, in each crop's
    camera, see ``effgrot_jax.crop_camera``); ``masks`` (V, S, S) bool, or None when the dataset
    has none. ``query_images`` (V, S, S, 3) uint8, optional: the same views as a query sees
    them when that differs from a reference's view (e.g. a detector's crop instead of the
    ground-truth one, see ``augment.detector_views``); None: queries see ``images``.
    ``symmetries`` (S, 3, 3): the object's symmetry rotations (identity first, see
    ``effgrot_jax.symmetry``), or None for an object without (or with unknown) symmetries.
    """

    name: str
    images: np.ndarray
    rotations: np.ndarray
    masks: np.ndarray | None
    query_images: np.ndarray | None = None
    symmetries: np.ndarray | None = None


class EvalObject(NamedTuple):
    """An object whose queries are separate from its reference pool (e.g. BOP train/test)."""

    name: str
    references: ObjectViews  # the pool the K references are chosen from by FPS
    queries: ObjectViews  # every view is a query
