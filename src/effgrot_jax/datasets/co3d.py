"""CO3D (Common Objects in 3D, v2 layout) sequences as object crops; one sequence is one object.

On-disk layout read here (paths in the annotations are relative to ROOT)::

    ROOT/<category>/frame_annotations.jgz     gzipped JSON list, one entry per frame:
        {"sequence_name", "frame_number", "image": {"path", "size": [H, W]}, "mask": {"path"},
         "viewpoint": {"R": 3x3, "T": 3, "focal_length": 2, "principal_point": 2,
                       "intrinsics_format": "ndc_norm_image_bounds" | "ndc_isotropic"}}
    ROOT/<category>/sequence_annotations.jgz  gzipped JSON list: {"sequence_name", "category", ...}
    ROOT/<image.path>, ROOT/<mask.path>       RGB frame, grey-level foreground probability mask

Rotation convention. CO3D stores PyTorch3D cameras: row vectors, ``X_cam = X_world @ R + T``,
camera axes x left, y up, z forward. The project's convention is OpenCV (column vectors, x right,
y down, z forward), so ``R_cv = diag(-1, -1, 1) @ R^T`` and ``t_cv = diag(-1, -1, 1) @ T``; the
sequence's world (point-cloud) frame plays the object frame. Intrinsics in pixels follow
PyTorch3D's NDC rules: ``s = (W/2, H/2)`` for ``ndc_norm_image_bounds`` or ``min(W, H)/2`` for
``ndc_isotropic``; ``f_px = f_ndc * s``, ``c_px = (W/2, H/2) - p_ndc * s``.

Frames are cropped square around the box of their mask (probability > 0.5); frames with an empty
mask are left out. Crops and labels are in each crop's camera (``effgrot_jax.crop_camera``),
from each frame's own intrinsics: ``correction`` as in ``datasets.bop`` (``warp`` by default).
"""

from __future__ import annotations

import functools
import gzip
import json
from pathlib import Path

import cv2
import numpy as np

from effgrot_jax import crop_camera
from effgrot_jax.datasets.crops import mask_box
from effgrot_jax.datasets.types import ObjectViews

_P3D_TO_CV = np.diag([-1.0, -1.0, 1.0])


def pytorch3d_to_opencv(R, T):
    """PyTorch3D row-vector camera ``R`` (..., 3, 3), ``T`` (..., 3) -> OpenCV ``R_cv``, ``t_cv``."""
    R, T = np.asarray(R, np.float64), np.asarray(T, np.float64)
    return _P3D_TO_CV @ np.swapaxes(R, -1, -2), T @ _P3D_TO_CV


def intrinsics_pixels(viewpoint: dict, image_size_hw) -> np.ndarray:
    """OpenCV intrinsics K (3, 3) in pixels of a CO3D viewpoint annotation."""
    height, width = (float(v) for v in image_size_hw)
    half = np.array([width / 2.0, height / 2.0])
    fmt = viewpoint.get("intrinsics_format", "ndc_norm_image_bounds")
    if fmt == "ndc_norm_image_bounds":
        scale = half
    elif fmt == "ndc_isotropic":
        scale = np.full(2, half.min())
    else:
        raise ValueError(f"CO3D: unknown intrinsics_format {fmt!r}")
    focal = np.asarray(viewpoint["focal_length"], np.float64) * scale
    centre = half - np.asarray(viewpoint["principal_point"], np.float64) * scale
    return np.array([[focal[0], 0.0, centre[0]], [0.0, focal[1], centre[1]], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=4)
def _read_jgz(path: str):
    if not Path(path).is_file():
        raise ValueError(f"CO3D dataset: missing file {path}")
    with gzip.open(path, "rt") as f:
        return json.load(f)


def list_sequences(root, category: str) -> list[str]:
    """Sequence names of a category, from its sequence_annotations.jgz, sorted."""
    entries = _read_jgz(str(Path(root) / category / "sequence_annotations.jgz"))
    return sorted(e["sequence_name"] for e in entries)


def sequence_frames(root, category: str, sequence_name: str) -> list[dict]:
    """The frame annotations of one sequence, by frame number."""
    frames = _read_jgz(str(Path(root) / category / "frame_annotations.jgz"))
    chosen = sorted((f for f in frames if f["sequence_name"] == sequence_name), key=lambda f: f["frame_number"])
    if not chosen:
        raise ValueError(f"CO3D dataset {root}: sequence {sequence_name!r} has no frames in category {category!r}")
    return chosen


def _read(root: Path, relative: str, flags: int) -> np.ndarray:
    path = root / relative
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ValueError(f"CO3D dataset: missing or unreadable file {path}")
    return image


def load_co3d_sequence(
    root,
    category: str,
    sequence_name: str,
    crop_size: int = 64,
    margin: float = 0.1,
    max_frames: int | None = None,
    correction: str = "warp",
) -> ObjectViews:
    """One sequence as ``ObjectViews`` named ``<category>/<sequence>`` (OpenCV rotations in the
    crop cameras, mask crops).

    ``max_frames``: keep that many frames, evenly spaced over the sequence.
    """
    root = Path(root)
    frames = sequence_frames(root, category, sequence_name)
    if max_frames is not None and max_frames < len(frames):
        keep = np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))
        frames = [frames[i] for i in keep]
    images, rots, masks = [], [], []
    for frame in frames:
        mask = _read(root, frame["mask"]["path"], cv2.IMREAD_GRAYSCALE) > 127
        box = mask_box(mask)
        if box is None:
            continue
        rgb = cv2.cvtColor(_read(root, frame["image"]["path"], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        if rgb.shape[:2] != mask.shape:
            raise ValueError(f"CO3D dataset: image and mask sizes differ for {frame['image']['path']}")
        R_cv, _ = pytorch3d_to_opencv(frame["viewpoint"]["R"], frame["viewpoint"]["T"])
        K = intrinsics_pixels(frame["viewpoint"], frame["image"].get("size", rgb.shape[:2]))
        crop, R_ray = crop_camera.cut_view(rgb, box, crop_size, margin, K, correction)
        images.append(crop)
        masks.append(crop_camera.cut_view(mask, box, crop_size, margin, K, correction)[0])
        rots.append(R_ray.T @ R_cv)
    if not images:
        raise ValueError(f"CO3D dataset: sequence {sequence_name!r} has no frame with a non-empty mask")
    return ObjectViews(
        name=f"{category}/{sequence_name}",
        images=np.stack(images),
        rotations=np.stack(rots).astype(np.float32),
        masks=np.stack(masks),
    )
