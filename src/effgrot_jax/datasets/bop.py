"""BOP-format datasets (e.g. LINEMOD as distributed for the BOP challenge) as object crops.

On-disk layout read here (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/models/models_info.json                 {"<obj_id>": {"diameter", ...}}
    ROOT/<split>/<scene_id:06d>/scene_gt.json    {"<im_id>": [{"cam_R_m2c": 9 floats row-major,
                                                               "cam_t_m2c": 3 floats, "obj_id"}]}
    ROOT/<split>/<scene_id:06d>/scene_gt_info.json  {"<im_id>": [{"bbox_obj": [x, y, w, h],
                                                               "bbox_visib": [x, y, w, h], ...}]}
    ROOT/<split>/<scene_id:06d>/rgb/<im_id:06d>.png (or .jpg)
    ROOT/<split>/<scene_id:06d>/mask_visib/<im_id:06d>_<gt_index:06d>.png   (optional)

``cam_R_m2c`` already is the project's rotation convention (object to OpenCV camera). Crops are
square around a box (``crops.crop_square``): ground-truth ``bbox_obj`` (or ``bbox_visib``), or,
for queries, a detection. Detections JSON (BOP's detection format, e.g. YOLOv5 boxes)::

    [{"scene_id": int, "image_id": int, "category_id": obj_id, "bbox": [x, y, w, h], "score": float}, ...]

Per annotated instance the highest-scoring detection of its object in its image is used; an
instance whose image has no detection of its object is left out (counted in ``skipped``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from effgrot_jax.datasets.crops import crop_square
from effgrot_jax.datasets.types import EvalObject, ObjectViews

BOX_KEYS = ("bbox_obj", "bbox_visib")


def _read_json(path: Path):
    if not path.is_file():
        raise ValueError(f"BOP dataset: missing file {path}")
    with open(path) as f:
        return json.load(f)


def object_ids(root) -> list[int]:
    """The object ids listed in ``ROOT/models/models_info.json``."""
    return sorted(int(k) for k in _read_json(Path(root) / "models" / "models_info.json"))


def object_name(obj_id: int) -> str:
    return f"obj_{int(obj_id):06d}"


def scene_dirs(root, split: str) -> list[Path]:
    """The scene folders of a split (those holding a scene_gt.json), sorted."""
    split_dir = Path(root) / split
    if not split_dir.is_dir():
        raise ValueError(f"BOP dataset: split folder {split_dir} does not exist")
    scenes = sorted(p for p in split_dir.iterdir() if (p / "scene_gt.json").is_file())
    if not scenes:
        raise ValueError(f"BOP dataset: no scenes (folders with scene_gt.json) under {split_dir}")
    return scenes


def split_object_ids(root, split: str) -> list[int]:
    """The object ids annotated anywhere in a split's scene_gt.json files."""
    ids = set()
    for scene in scene_dirs(root, split):
        for instances in _read_json(scene / "scene_gt.json").values():
            ids.update(int(gt["obj_id"]) for gt in instances)
    return sorted(ids)


def load_detections(path) -> dict[tuple[int, int, int], list[float]]:
    """Best-scoring box per (scene_id, image_id, category_id) from a detections JSON."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"`detections`: file {path} does not exist")
    with open(path) as f:
        entries = json.load(f)
    if not isinstance(entries, list):
        raise ValueError(f"`detections` {path}: expected a JSON list of detections")
    best: dict[tuple[int, int, int], tuple[float, list[float]]] = {}
    for i, det in enumerate(entries):
        missing = {"scene_id", "image_id", "category_id", "bbox"} - set(det)
        if missing:
            raise ValueError(f"`detections` {path}: entry {i} lacks {sorted(missing)}")
        key = (int(det["scene_id"]), int(det["image_id"]), int(det["category_id"]))
        score = float(det.get("score", 1.0))
        if key not in best or score > best[key][0]:
            best[key] = (score, [float(v) for v in det["bbox"]])
    return {key: box for key, (_, box) in best.items()}


def _read_rgb(scene: Path, im_id: int) -> np.ndarray:
    for ext in (".png", ".jpg"):
        path = scene / "rgb" / f"{im_id:06d}{ext}"
        if path.is_file():
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"BOP dataset: cannot read image {path}")
            return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise ValueError(f"BOP dataset: missing image {scene / 'rgb' / f'{im_id:06d}.png'} (or .jpg)")


def load_bop_views(
    root,
    obj_id: int,
    split: str,
    crop_size: int = 64,
    margin: float = 0.1,
    box: str = "bbox_obj",
    detections: dict | None = None,
    max_views: int | None = None,
) -> ObjectViews:
    """All annotated views of object ``obj_id`` in ``split`` as square crops.

    ``box``: ground-truth box key (``bbox_obj`` or ``bbox_visib``); ``detections``: output of
    :func:`load_detections`, used instead of ground-truth boxes when given. ``max_views``: keep
    that many views, evenly spaced. Masks come from ``mask_visib`` where the folder exists.
    """
    if box not in BOX_KEYS:
        raise ValueError(f"`box` must be one of {BOX_KEYS}, got {box!r}")
    known = object_ids(root)
    if int(obj_id) not in known:
        raise ValueError(f"`obj_id` {obj_id} is not in models_info.json (ids: {known})")
    images, rots, masks, skipped = [], [], [], 0
    with_masks = True
    for scene in scene_dirs(root, split):
        scene_id = int(scene.name)
        scene_gt = _read_json(scene / "scene_gt.json")
        scene_info = _read_json(scene / "scene_gt_info.json")
        for im_key in sorted(scene_gt, key=int):
            instances = [(i, gt) for i, gt in enumerate(scene_gt[im_key]) if int(gt["obj_id"]) == int(obj_id)]
            if not instances:
                continue
            im_id = int(im_key)
            rgb = None
            for gt_index, gt in instances:
                if detections is not None:
                    crop_box = detections.get((scene_id, im_id, int(obj_id)))
                else:
                    crop_box = scene_info[im_key][gt_index][box]
                if crop_box is None or crop_box[2] <= 0 or crop_box[3] <= 0:
                    skipped += 1
                    continue
                rgb = _read_rgb(scene, im_id) if rgb is None else rgb
                images.append(crop_square(rgb, crop_box, crop_size, margin))
                rots.append(np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3))
                mask_path = scene / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png"
                if with_masks and mask_path.is_file():
                    mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127
                    masks.append(crop_square(mask, crop_box, crop_size, margin))
                else:
                    with_masks = False
    if not images:
        raise ValueError(f"BOP dataset {root}: object {obj_id} has no usable views in split {split!r}")
    if skipped:
        print(f"bop: object {obj_id}, split {split}: {skipped} instances without a box left out", file=sys.stderr)
    keep = np.arange(len(images))
    if max_views is not None and max_views < len(images):
        keep = np.unique(np.linspace(0, len(images) - 1, max_views).round().astype(int))
    return ObjectViews(
        name=object_name(obj_id),
        images=np.stack(images)[keep],
        rotations=_orthonormalise(np.stack(rots)[keep]),
        masks=np.stack(masks)[keep] if with_masks else None,
    )


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    """Nearest rotations (V, 3, 3) float32: BOP stores R rounded to a few decimals."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, -1] *= d[:, None]
    return (u @ vt).astype(np.float32)


def load_bop_eval_objects(
    root,
    obj_ids=None,
    ref_split: str = "train",
    query_split: str = "test",
    detections=None,
    crop_size: int = 64,
    margin: float = 0.1,
    max_ref_views: int | None = None,
) -> list:
    """``EvalObject``s: the reference pool from ``ref_split`` cropped by ground-truth
    boxes, the queries from ``query_split`` cropped by ground truth or by ``detections`` (a path).
    ``obj_ids`` None: every object annotated in both splits."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"BOP dataset root {root} is not a directory")
    if obj_ids is None:  # every object annotated in both splits
        ids = sorted(set(split_object_ids(root, ref_split)) & set(split_object_ids(root, query_split)))
    else:
        ids = [int(i) for i in obj_ids]
    dets = None if detections is None else load_detections(detections)
    objects = []
    for obj_id in ids:
        refs = load_bop_views(root, obj_id, ref_split, crop_size, margin, max_views=max_ref_views)
        queries = load_bop_views(root, obj_id, query_split, crop_size, margin, detections=dets)
        objects.append(EvalObject(name=refs.name, references=refs, queries=queries))
    return objects
