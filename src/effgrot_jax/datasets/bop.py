"""BOP-format datasets (e.g. LINEMOD as distributed for the BOP challenge) as object crops.

On-disk layout read here (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/models/models_info.json                 {"<obj_id>": {"diameter", "symmetries_discrete",
                                                               "symmetries_continuous", ...}}
    ROOT/<split>/<scene_id:06d>/scene_gt.json    {"<im_id>": [{"cam_R_m2c": 9 floats row-major,
                                                               "cam_t_m2c": 3 floats, "obj_id"}]}
    ROOT/<split>/<scene_id:06d>/scene_gt_info.json  {"<im_id>": [{"bbox_obj": [x, y, w, h],
                                                               "bbox_visib": [x, y, w, h], "visib_fract"}]}
    ROOT/<split>/<scene_id:06d>/scene_camera.json   {"<im_id>": {"cam_K": 9 floats row-major, ...}}
    ROOT/<split>/<scene_id:06d>/rgb/<im_id:06d>.png (or .jpg)
    ROOT/<split>/<scene_id:06d>/mask_visib/<im_id:06d>_<gt_index:06d>.png   (optional)

``cam_R_m2c`` already is the project's rotation convention (object to OpenCV camera). Crops are
square around a box: ground-truth ``bbox_obj`` (or ``bbox_visib``), or, for queries, a detection.
They are cut in the *crop camera* (``effgrot_jax.crop_camera``): by default resampled through the
homography onto the camera turned towards the crop centre (``correction="warp"``), with labels
``R_crop = R_ray^T cam_R_m2c``; ``"rotate"`` cuts a plain window and rotates the labels (first
order), ``"none"`` neither (the uncorrected reading, for comparison). Predictions in the crop
camera go back to the frame's with ``crop_camera.from_crop_camera``. ``cam_K`` comes from each
image's ``scene_camera.json`` entry.

Instances with ``visib_fract`` below ``min_visib_fract`` (0.1, BOP's rule for its targets) are
left out. Detections JSON (BOP's detection format, e.g. YOLOv5 boxes)::

    [{"scene_id": int, "image_id": int, "category_id": obj_id, "bbox": [x, y, w, h], "score": float}, ...]

Each annotated instance gets its own detection: among the detections of its object in its image,
pairs are matched greedily by IoU with the instance's ``bbox_visib`` (highest first, each detection
used once); an instance left without an overlapping detection is left out (counted as skipped).
Symmetries come from ``models_info.json`` (``effgrot_jax.symmetry``) into ``ObjectViews.symmetries``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from effgrot_jax import crop_camera, symmetry
from effgrot_jax.datasets.types import EvalObject, ObjectViews

BOX_KEYS = ("bbox_obj", "bbox_visib")
MIN_VISIB_FRACT = 0.1


def _read_json(path: Path):
    if not path.is_file():
        raise ValueError(f"BOP dataset: missing file {path}")
    with open(path) as f:
        return json.load(f)


def models_info(root) -> dict[int, dict]:
    """``ROOT/models/models_info.json`` by integer object id."""
    return {int(k): v for k, v in _read_json(Path(root) / "models" / "models_info.json").items()}


def object_ids(root) -> list[int]:
    """The object ids listed in ``ROOT/models/models_info.json``."""
    return sorted(models_info(root))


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


def load_detections(path) -> dict[tuple[int, int, int], list[tuple[float, list[float]]]]:
    """Every detection ``(score, [x, y, w, h])`` per (scene_id, image_id, category_id), best score first."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"`detections`: file {path} does not exist")
    with open(path) as f:
        entries = json.load(f)
    if not isinstance(entries, list):
        raise ValueError(f"`detections` {path}: expected a JSON list of detections")
    found: dict[tuple[int, int, int], list[tuple[float, list[float]]]] = {}
    for i, det in enumerate(entries):
        missing = {"scene_id", "image_id", "category_id", "bbox"} - set(det)
        if missing:
            raise ValueError(f"`detections` {path}: entry {i} lacks {sorted(missing)}")
        key = (int(det["scene_id"]), int(det["image_id"]), int(det["category_id"]))
        found.setdefault(key, []).append((float(det.get("score", 1.0)), [float(v) for v in det["bbox"]]))
    return {key: sorted(boxes, key=lambda d: -d[0]) for key, boxes in found.items()}


def box_iou(a, b) -> float:
    """Intersection over union of two [x, y, w, h] boxes."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def match_detections(gt_boxes: list, detections: list) -> list:
    """One detection box (or None) per ground-truth box: greedy by IoU, each detection used once,
    only overlapping pairs (IoU > 0) matched. ``detections``: ``[(score, box), ...]``."""
    pairs = sorted(
        ((box_iou(g, d[1]), gi, di) for gi, g in enumerate(gt_boxes) for di, d in enumerate(detections)),
        key=lambda p: -p[0],
    )
    matched: list = [None] * len(gt_boxes)
    used = set()
    for iou, gi, di in pairs:
        if iou > 0 and matched[gi] is None and di not in used:
            matched[gi] = detections[di][1]
            used.add(di)
    return matched


def _read_rgb(scene: Path, im_id: int) -> np.ndarray:
    for ext in (".png", ".jpg"):
        path = scene / "rgb" / f"{im_id:06d}{ext}"
        if path.is_file():
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"BOP dataset: cannot read image {path}")
            return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise ValueError(f"BOP dataset: missing image {scene / 'rgb' / f'{im_id:06d}.png'} (or .jpg)")


def _camera_K(scene_camera: dict, im_key: str, scene: Path) -> np.ndarray:
    entry = scene_camera.get(im_key)
    if entry is None or "cam_K" not in entry:
        raise ValueError(f"BOP dataset: {scene / 'scene_camera.json'} has no cam_K for image {im_key}")
    return np.asarray(entry["cam_K"], np.float64).reshape(3, 3)


def _instance_boxes(scene_info: dict, im_key: str, instances, box: str, dets, key, min_visib_fract: float):
    """``[(gt_index, gt, crop box or None)]`` of the visible instances; the number left invisible."""
    infos = scene_info[im_key]
    visible = [(i, gt) for i, gt in instances if float(infos[i].get("visib_fract", 1.0)) >= min_visib_fract]
    if dets is None:
        return [(i, gt, infos[i][box]) for i, gt in visible], len(instances) - len(visible)
    matched = match_detections([infos[i]["bbox_visib"] for i, _ in visible], dets.get(key, []))
    return [(i, gt, m) for (i, gt), m in zip(visible, matched)], len(instances) - len(visible)


def load_bop_views(
    root,
    obj_id: int,
    split: str,
    crop_size: int = 64,
    margin: float = 0.1,
    box: str = "bbox_obj",
    detections: dict | None = None,
    max_views: int | None = None,
    min_visib_fract: float = MIN_VISIB_FRACT,
    correction: str = "warp",
    symmetry_step_deg: float = symmetry.DEFAULT_STEP_DEG,
) -> ObjectViews:
    """All annotated views of object ``obj_id`` in ``split`` as square crops in crop cameras.

    ``box``: ground-truth box key (``bbox_obj`` or ``bbox_visib``); ``detections``: output of
    :func:`load_detections`, matched to instances and used instead of ground-truth boxes when
    given. ``max_views``: keep that many views, evenly spaced. ``correction``: see the module
    docstring. Masks come from ``mask_visib`` where the folder exists.
    """
    if box not in BOX_KEYS:
        raise ValueError(f"`box` must be one of {BOX_KEYS}, got {box!r}")
    if correction not in crop_camera.CORRECTIONS:
        raise ValueError(f"`correction` must be one of {crop_camera.CORRECTIONS}, got {correction!r}")
    info = models_info(root)
    if int(obj_id) not in info:
        raise ValueError(f"`obj_id` {obj_id} is not in models_info.json (ids: {sorted(info)})")
    images, rots, masks, undetected, invisible = [], [], [], 0, 0
    with_masks = True
    for scene in scene_dirs(root, split):
        scene_id = int(scene.name)
        scene_gt = _read_json(scene / "scene_gt.json")
        scene_info = _read_json(scene / "scene_gt_info.json")
        scene_camera = None if correction == "none" else _read_json(scene / "scene_camera.json")
        for im_key in sorted(scene_gt, key=int):
            instances = [(i, gt) for i, gt in enumerate(scene_gt[im_key]) if int(gt["obj_id"]) == int(obj_id)]
            if not instances:
                continue
            im_id = int(im_key)
            chosen, hidden = _instance_boxes(
                scene_info, im_key, instances, box, detections, (scene_id, im_id, int(obj_id)), min_visib_fract
            )
            invisible += hidden
            K = None if scene_camera is None else _camera_K(scene_camera, im_key, scene)
            rgb = None
            for gt_index, gt, crop_box in chosen:
                if crop_box is None or crop_box[2] <= 0 or crop_box[3] <= 0:
                    undetected += 1
                    continue
                rgb = _read_rgb(scene, im_id) if rgb is None else rgb
                crop, R_ray = crop_camera.cut_view(rgb, crop_box, crop_size, margin, K, correction)
                images.append(crop)
                rots.append(R_ray.T @ np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3))
                mask_path = scene / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png"
                if with_masks and mask_path.is_file():
                    mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127
                    masks.append(crop_camera.cut_view(mask, crop_box, crop_size, margin, K, correction)[0])
                else:
                    with_masks = False
    if not images:
        raise ValueError(f"BOP dataset {root}: object {obj_id} has no usable views in split {split!r}")
    if undetected or invisible:
        print(
            f"bop: object {obj_id}, split {split}: left out {invisible} instances with visib_fract < "
            f"{min_visib_fract} and {undetected} without a box",
            file=sys.stderr,
        )
    keep = np.arange(len(images))
    if max_views is not None and max_views < len(images):
        keep = np.unique(np.linspace(0, len(images) - 1, max_views).round().astype(int))
    return ObjectViews(
        name=object_name(obj_id),
        images=np.stack(images)[keep],
        rotations=_orthonormalise(np.stack(rots)[keep]),
        masks=np.stack(masks)[keep] if with_masks else None,
        symmetries=symmetry.group_or_none(info[int(obj_id)], symmetry_step_deg, object_name(obj_id)),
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
    min_visib_fract: float = MIN_VISIB_FRACT,
    correction: str = "warp",
) -> list:
    """``EvalObject``s: the reference pool from ``ref_split`` cropped by ground-truth
    boxes, the queries from ``query_split`` cropped by ground truth or by ``detections`` (a path).
    ``obj_ids`` None: every object annotated in both splits. With ``ref_split == query_split``
    (and no detections) the objects are plain ``ObjectViews`` of that split, evaluated as data_gen
    renders are: references by FPS, the other views queries."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"BOP dataset root {root} is not a directory")
    if obj_ids is None:  # every object annotated in both splits
        ids = sorted(set(split_object_ids(root, ref_split)) & set(split_object_ids(root, query_split)))
    else:
        ids = [int(i) for i in obj_ids]
    if ref_split == query_split:
        if detections is not None:
            raise ValueError("`detections` need a query split apart from the reference split")
        return [
            load_bop_views(
                root,
                obj_id,
                query_split,
                crop_size=crop_size,
                margin=margin,
                min_visib_fract=min_visib_fract,
                correction=correction,
            )
            for obj_id in ids
        ]
    dets = None if detections is None else load_detections(detections)
    common = {"crop_size": crop_size, "margin": margin, "min_visib_fract": min_visib_fract, "correction": correction}
    objects = []
    for obj_id in ids:
        refs = load_bop_views(root, obj_id, ref_split, max_views=max_ref_views, **common)
        queries = load_bop_views(root, obj_id, query_split, detections=dets, **common)
        objects.append(EvalObject(name=refs.name, references=refs, queries=queries))
    return objects
