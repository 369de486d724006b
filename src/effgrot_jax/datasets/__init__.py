"""Dataset loaders; every one yields ``types.ObjectViews`` (or ``types.EvalObject`` with separate queries).

``load(format, path, ...)`` dispatches on the format name (``FORMATS``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from effgrot_jax.datasets import bop, co3d, renders

FORMATS = ("renders", "bop", "co3d")


def load(
    fmt: str,
    path,
    *,
    split: str = "test",
    crop_size: int = 64,
    objects: Sequence[str] | None = None,
    margin: float = 0.1,
    bop_ref_split: str = "train",
    bop_query_split: str = "test",
    detections=None,
    categories: Sequence[str] = (),
    max_frames: int = 200,
    max_sequences: int | None = None,
    correction: str = "warp",
    min_visib_fract: float = bop.MIN_VISIB_FRACT,
) -> list:
    """The evaluation objects of a data_gen folder (``renders``), a BOP dataset or a CO3D dataset.

    ``objects``: names to keep (renders objects, CO3D sequences) or BOP object ids (all if None or
    empty). ``renders``: the objects of ``split``, at their stored size (predictors resize to their
    crop size). ``bop``: ``EvalObject``s, references from ``bop_ref_split`` cropped by ground-truth
    boxes, queries from ``bop_query_split`` cropped by ground truth or by ``detections`` (a path).
    ``co3d``: the sequences of ``categories``, ``max_frames`` frames each, ``max_sequences`` per category.
    ``bop`` and ``co3d`` crop full frames in crop cameras by ``correction`` (``crop_camera.CORRECTIONS``);
    ``bop`` skips instances with ``visib_fract`` below ``min_visib_fract``.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown dataset format {fmt!r}; known: {', '.join(FORMATS)}")
    if not Path(path).is_dir():
        raise ValueError(f"`--data` {str(path)!r} is not a directory")
    wanted = list(objects) if objects else None
    if fmt == "renders":
        dataset = renders.open_renders(path)
        names = dataset.object_names(split)
        if wanted:
            missing = sorted(set(wanted) - set(names))
            if missing:
                raise ValueError(f"`--objects`: {missing} not in split {split!r} of {path}")
            names = [n for n in names if n in wanted]
        if not names:
            raise ValueError(f"`--data` {path}: no objects in split {split!r}")
        return [dataset.load(n) for n in names]
    if fmt == "bop":
        return bop.load_bop_eval_objects(
            path,
            obj_ids=None if wanted is None else [int(i) for i in wanted],
            ref_split=bop_ref_split,
            query_split=bop_query_split,
            detections=detections,
            crop_size=crop_size,
            margin=margin,
            min_visib_fract=min_visib_fract,
            correction=correction,
        )
    if not categories:
        raise ValueError("`--format co3d` needs `--category` (comma-separated CO3D categories)")
    loaded = []
    for category in categories:
        names = co3d.list_sequences(path, category)
        if wanted:
            names = [n for n in names if n in wanted]
        loaded += [
            co3d.load_co3d_sequence(
                path, category, n, crop_size=crop_size, margin=margin, max_frames=max_frames, correction=correction
            )
            for n in names[:max_sequences]
        ]
    return loaded
