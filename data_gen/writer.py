"""Writing format version 1: crops, byte-deterministic PNG/npz files, atomic objects and manifest.

Every byte-compared file is a function of the settings and seed only: no timestamps (npz members
get a fixed zip date), PNG compression fixed, objects written to a temporary folder and renamed.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np

from effgrot_jax.datasets.renders import FORMAT, FORMAT_VERSION  # noqa: F401 - one definition, shared
from effgrot_jax.files import remove_stale_temporaries, write_text_atomic

TMP_PREFIX = ".tmp-"
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3]
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def crop_boxes(masks: np.ndarray, margin: float) -> np.ndarray:
    """Square integer crop boxes (V, 4) ``[x0, y0, x1, y1]`` (pixel edges) around each mask (V, H, W).

    The side is the tight box's longer side times ``1 + 2 * margin``, centred on the tight box.
    Raises ValueError if a mask is empty.
    """
    boxes = np.zeros((len(masks), 4), np.int64)
    for v, mask in enumerate(masks):
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            raise ValueError(f"view {v}: the object is not visible (empty mask)")
        side = int(np.ceil(max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1) * (1.0 + 2.0 * margin)))
        cx, cy = (xs.min() + xs.max() + 1) / 2.0, (ys.min() + ys.max() + 1) / 2.0
        x0, y0 = int(np.floor(cx - side / 2.0)), int(np.floor(cy - side / 2.0))
        boxes[v] = [x0, y0, x0 + side, y0 + side]
    return boxes


def crop_rgba(rgb: np.ndarray, mask: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """One (S, S, 4) uint8 RGBA crop of rgb (H, W, 3), mask (H, W) over ``box``, zero outside the render."""
    x0, y0, x1, y1 = (int(c) for c in box)
    rgba = np.concatenate([rgb, mask[..., None].astype(np.uint8) * 255], axis=-1)
    h, w = mask.shape
    window = np.zeros((y1 - y0, x1 - x0, 4), np.uint8)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    window[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = rgba[sy0:sy1, sx0:sx1]
    interpolation = cv2.INTER_AREA if x1 - x0 >= size else cv2.INTER_LINEAR
    return cv2.resize(window, (size, size), interpolation=interpolation)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB (H, W, 3) or RGBA (H, W, 4) uint8 image."""
    code = cv2.COLOR_RGBA2BGRA if image.shape[-1] == 4 else cv2.COLOR_RGB2BGR
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, code), _PNG_PARAMS)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like ``np.savez`` (``np.load`` reads it), with fixed zip dates so the bytes are reproducible."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for key in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(arrays[key]), allow_pickle=False)
            archive.writestr(zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE), buffer.getvalue())


def write_folder_atomic(final: Path, files: dict[str, bytes], arrays: dict[str, np.ndarray] | None = None) -> None:
    """Writes the folder ``final`` atomically: into a temporary sibling folder, then one rename.

    ``files``: relative path -> bytes (e.g. ``views/0000.png``); ``arrays``, if given, go to ``cameras.npz``.
    If another process already completed the same folder (an orphaned worker of a killed
    run), its copy is kept: both are byte-identical.
    """
    tmp = final.with_name(f"{TMP_PREFIX}{final.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    for rel, data in files.items():
        path = tmp / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    if arrays is not None:
        save_npz(tmp / "cameras.npz", arrays)
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
        shutil.rmtree(tmp)


def remove_partial_writes(folders, atomic_files) -> None:
    """Deletes what a run killed mid-write left behind: the temporary folders and files (``TMP_PREFIX``)
    in ``folders``, and the temporaries of the files in ``atomic_files`` (written by ``write_json_atomic``).
    Call it only when a run resumes its own output, where nothing else is writing."""
    for folder in folders:
        for path in Path(folder).glob(f"{TMP_PREFIX}*"):
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
    for path in atomic_files:
        remove_stale_temporaries(path)


def write_json_atomic(path: Path, data: dict) -> None:
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
