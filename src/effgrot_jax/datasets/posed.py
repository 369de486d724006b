"""Posed photos of one object: image files with rotations, read and checked before any work.

Three formats (``read_posed_photos(path)`` tells them apart):

- ``bop``: a BOP scene folder: ``scene_gt.json`` (``cam_R_m2c``), ``scene_camera.json`` (``cam_K``),
  ``rgb/<im_id:06d>.png|jpg``; boxes from ``scene_gt_info.json`` (``bbox_obj``) where it exists,
  masks from ``mask_visib/<im_id:06d>_<instance:06d>.png`` where they exist.
- ``colmap``: a COLMAP text model folder (``cameras.txt``, ``images.txt``: world-to-camera
  quaternions ``QW QX QY QZ``, the world being the object's frame); images in ``images=`` (default:
  the first ``images/`` folder found in the model folder or the two above it).
- ``table``: a ``.json`` list of objects or a ``.csv`` with a header, one photo each:
  ``image`` (path, relative to the table's folder), exactly one of ``R`` (9 numbers, row-major, or
  3x3 nested) and ``quaternion`` (``w x y z``), optionally ``box`` (``x0 y0 x1 y1`` pixel edges),
  ``K`` (``fx fy cx cy`` or 9 numbers) and ``mask`` (path). CSV cells hold numbers separated by
  spaces. Rotations are in ``convention`` (default ``opencv``, see ``effgrot_jax.conventions``).

Every rotation comes back in the project's convention (object to OpenCV camera). Problems
(missing files, rotations that are not rotations, counts that do not match, boxes outside the
image) raise a ``ValueError`` naming the file and line (``path:line``) before any image is read.
"""

from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from effgrot_jax import conventions
from effgrot_jax.datasets import crops
from effgrot_jax.datasets.types import ObjectViews

FORMATS = ("bop", "colmap", "table")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
ROTATION_TOLERANCE = 1e-3  # max |R^T R - I|: BOP and hand-written files round to a few decimals
QUATERNION_TOLERANCE = 1e-2  # max | |q| - 1 |: a larger one is more likely a wrong column than rounding
# COLMAP camera models: how many leading parameters are (fx, fy, cx, cy) or (f, cx, cy).
_COLMAP_FOCAL = {
    "SIMPLE_PINHOLE": 1,
    "SIMPLE_RADIAL": 1,
    "RADIAL": 1,
    "SIMPLE_RADIAL_FISHEYE": 1,
    "RADIAL_FISHEYE": 1,
    "PINHOLE": 2,
    "OPENCV": 2,
    "FULL_OPENCV": 2,
    "OPENCV_FISHEYE": 2,
    "FOV": 2,
    "THIN_PRISM_FISHEYE": 2,
}


class PosedPhoto(NamedTuple):
    image: Path
    rotation: np.ndarray  # (3, 3) float64, object to OpenCV camera
    box: tuple[float, float, float, float] | None  # x0, y0, x1, y1 in pixel edges; None: mask or whole image
    K: np.ndarray | None  # (3, 3) float64 intrinsics, None when unknown
    mask: Path | None
    source: str  # "file:line" that described the photo, for messages


def detect_format(path) -> str:
    path = Path(path)
    if path.is_file() and path.suffix.lower() in (".json", ".csv"):
        return "table"
    if (path / "scene_gt.json").is_file():
        return "bop"
    if (path / "images.txt").is_file():
        return "colmap"
    raise ValueError(
        f"posed photos {path}: not a BOP scene (scene_gt.json), a COLMAP text model (images.txt) or a .json/.csv table"
    )


def read_posed_photos(
    path,
    format: str | None = None,
    *,
    obj_id: int | None = None,
    images=None,
    masks=None,
    convention: str = conventions.DEFAULT,
) -> list[PosedPhoto]:
    """The photos described at ``path``, checked (files, rotations, boxes inside their images).

    ``format``: one of ``FORMATS`` (default: detected); ``obj_id``: the BOP object (default: the
    scene's only one); ``images``: COLMAP's image folder; ``masks``: a folder of masks named like
    the images (``<stem>.png``; COLMAP and tables without a ``mask`` column); ``convention``: of
    a table's rotations.
    """
    path = Path(path)
    format = format or detect_format(path)
    if format == "bop":
        photos = read_bop_scene(path, obj_id)
    elif format == "colmap":
        photos = read_colmap(path, images)
    elif format == "table":
        photos = read_table(path, conventions.check_convention(convention))
    else:
        raise ValueError(f"`format` must be one of {FORMATS}, got {format!r}")
    if masks is not None:
        photos = [p if p.mask is not None else p._replace(mask=mask_for(p, Path(masks))) for p in photos]
    if not photos:
        raise ValueError(f"posed photos {path}: no photos found")
    for photo in photos:
        check_photo(photo)
    return photos


# ----------------------------------------------------------------------------- checks


def _numbers(values, count, what: str, source: str) -> np.ndarray:
    """``values`` (numbers, nested lists or a string of numbers) as a float64 array of ``count`` numbers."""
    try:
        array = np.asarray(values.split() if isinstance(values, str) else values, np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{source}: `{what}` must be numbers, got {values!r}") from None
    counts = (count,) if isinstance(count, int) else count
    if array.size not in counts or not np.all(np.isfinite(array)):
        raise ValueError(f"{source}: `{what}` must be {' or '.join(map(str, counts))} finite numbers, got {values!r}")
    return array


def rotation_from(values, source: str, what: str = "R") -> np.ndarray:
    """A checked rotation (3, 3) from 9 numbers (row-major), snapped to the nearest rotation."""
    R = _numbers(values, 9, what, source).reshape(3, 3)
    error = np.abs(R.T @ R - np.eye(3)).max()
    if error > ROTATION_TOLERANCE:
        raise ValueError(f"{source}: `{what}` is not a rotation (max |R^T R - I| = {error:.2g} > {ROTATION_TOLERANCE})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{source}: `{what}` is a reflection (det < 0), not a rotation")
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def rotation_from_quaternion(values, source: str) -> np.ndarray:
    q = _numbers(values, 4, "quaternion", source)
    if abs(np.linalg.norm(q) - 1.0) > QUATERNION_TOLERANCE:
        raise ValueError(
            f"{source}: quaternion {q.tolist()} is not a unit quaternion (w x y z): |q| = {np.linalg.norm(q):.4g}"
        )
    return conventions.quaternion_to_matrix(q)


def intrinsics_from(values, source: str) -> np.ndarray:
    """K (3, 3) from ``fx fy cx cy`` or 9 numbers (row-major); focal lengths must be positive."""
    numbers = _numbers(values, (4, 9), "K", source)
    K = (
        np.array([[numbers[0], 0, numbers[2]], [0, numbers[1], numbers[3]], [0, 0, 1.0]])
        if numbers.size == 4
        else numbers.reshape(3, 3)
    )
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"{source}: `K` must have positive focal lengths and last row 0 0 1, got {K.tolist()}")
    return K


def image_size(path: Path, source: str) -> tuple[int, int]:
    """(width, height) from the file's header."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise ValueError(f"{source}: image file {path} does not exist")
    try:
        with Image.open(path) as image:
            return image.size
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"{source}: cannot read image {path}: {error}") from None


def check_photo(photo: PosedPhoto) -> None:
    """Raises ValueError (naming ``photo.source``) for a missing file or a box outside the image."""
    width, height = image_size(photo.image, photo.source)
    if photo.mask is not None and image_size(photo.mask, photo.source) != (width, height):
        raise ValueError(f"{photo.source}: mask {photo.mask} is not the size of its image ({width}x{height})")
    if photo.box is not None:
        x0, y0, x1, y1 = photo.box
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(
                f"{photo.source}: box {list(photo.box)} (x0 y0 x1 y1) is not inside the "
                f"{width}x{height} image {photo.image.name}"
            )


def box_from_xywh(values, source: str) -> tuple[float, float, float, float]:
    x, y, w, h = _numbers(values, 4, "bbox", source)
    return (x, y, x + w, y + h)


def mask_for(photo: PosedPhoto, folder: Path) -> Path:
    path = folder / f"{photo.image.stem}.png"
    if not path.is_file():
        raise ValueError(f"{photo.source}: no mask {path} for image {photo.image.name} in `masks` {folder}")
    return path


# ----------------------------------------------------------------------------- JSON with line numbers


def json_entries(path: Path) -> list[tuple[object, object, int]]:
    """``(key or index, value, line)`` of each top-level entry of a JSON object or list file."""
    if not path.is_file():
        raise ValueError(f"missing file {path}")
    text = path.read_text()
    try:
        whole = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}:{error.lineno}: not valid JSON ({error.msg})") from None
    if not isinstance(whole, (dict, list)):
        raise ValueError(f"{path}:1: expected a JSON object or list at the top level")
    decoder, separators, entries = json.JSONDecoder(), re.compile(r"[\s,]*"), []
    position = separators.match(text).end() + 1  # just past the opening bracket
    while True:
        position = separators.match(text, position).end()
        if text[position] in "]}":
            return entries
        line = text.count("\n", 0, position) + 1
        key = len(entries)
        if isinstance(whole, dict):
            key, position = decoder.raw_decode(text, position)
            position = re.compile(r"\s*:\s*").match(text, position).end()
        value, position = decoder.raw_decode(text, position)
        entries.append((key, value, line))


# ----------------------------------------------------------------------------- BOP


def _bop_image(scene: Path, im_id: int, source: str) -> Path:
    for suffix in IMAGE_SUFFIXES:
        path = scene / "rgb" / f"{im_id:06d}{suffix}"
        if path.is_file():
            return path
    raise ValueError(f"{source}: missing image {scene / 'rgb' / f'{im_id:06d}.png'} (or .jpg)")


def read_bop_scene(scene, obj_id: int | None = None) -> list[PosedPhoto]:
    """Every annotated instance of ``obj_id`` (default: the scene's only object) in a BOP scene folder."""
    scene = Path(scene)
    gt_path, camera_path, info_path = (scene / n for n in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"))
    gt = json_entries(gt_path)
    cameras = {str(key): (value, line) for key, value, line in json_entries(camera_path)}
    info = {str(key): value for key, value, _ in json_entries(info_path)} if info_path.is_file() else None
    ids = sorted({int(instance["obj_id"]) for _, instances, _ in gt for instance in instances})
    if obj_id is None:
        if len(ids) != 1:
            raise ValueError(f"{gt_path}: the scene shows objects {ids}; choose one with `obj_id`")
        obj_id = ids[0]
    elif int(obj_id) not in ids:
        raise ValueError(f"{gt_path}: object {obj_id} is not annotated (objects: {ids})")
    photos = []
    for im_key, instances, line in gt:
        source = f"{gt_path}:{line}"
        if str(im_key) not in cameras:
            raise ValueError(f"{source}: image {im_key} has no entry in {camera_path}")
        camera, camera_line = cameras[str(im_key)]
        K = intrinsics_from(camera.get("cam_K"), f"{camera_path}:{camera_line}")
        if info is not None and len(info.get(str(im_key), [])) != len(instances):
            raise ValueError(
                f"{source}: image {im_key} has {len(instances)} instances in scene_gt.json but "
                f"{len(info.get(str(im_key), []))} in {info_path}"
            )
        for index, instance in enumerate(instances):
            if int(instance["obj_id"]) != int(obj_id):
                continue
            where = f"{source} (image {im_key}, instance {index})"
            mask = scene / "mask_visib" / f"{int(im_key):06d}_{index:06d}.png"
            box = None if info is None else box_from_xywh(info[str(im_key)][index]["bbox_obj"], where)
            photos.append(
                PosedPhoto(
                    _bop_image(scene, int(im_key), where),
                    rotation_from(instance.get("cam_R_m2c"), where, "cam_R_m2c"),
                    box,
                    K,
                    mask if mask.is_file() else None,
                    where,
                )
            )
    return photos


# ----------------------------------------------------------------------------- COLMAP


def _data_lines(path: Path):
    """``(line number, tokens)`` of the lines of a COLMAP text file that are not comments."""
    if not path.is_file():
        raise ValueError(f"missing file {path}")
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.startswith("#"):
            yield number, line.split()


def read_colmap_cameras(path: Path) -> dict[int, tuple[np.ndarray, tuple[int, int]]]:
    """``{camera id: (K (3, 3), (width, height))}`` of a COLMAP ``cameras.txt``."""
    cameras = {}
    for number, tokens in _data_lines(path):
        if not tokens:
            continue
        source = f"{path}:{number}"
        if len(tokens) < 5 or tokens[1] not in _COLMAP_FOCAL:
            raise ValueError(
                f"{source}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS with a model in "
                f"{sorted(_COLMAP_FOCAL)}, got {' '.join(tokens)!r}"
            )
        focals = _COLMAP_FOCAL[tokens[1]]
        params = _numbers(tokens[4:], len(tokens) - 4, "PARAMS", source)
        if len(params) < focals + 2:
            raise ValueError(
                f"{source}: camera model {tokens[1]} needs at least {focals + 2} PARAMS, got {len(params)}"
            )
        fx, fy = (params[0], params[0]) if focals == 1 else params[:2]
        cx, cy = params[focals : focals + 2]
        if np.any(params[focals + 2 :] != 0):
            print(
                f"{source}: camera model {tokens[1]} has distortion, which is ignored: undistort the "
                "images first (colmap image_undistorter) for exact rotations",
                file=sys.stderr,
            )
        size = _numbers(tokens[2:4], 2, "WIDTH HEIGHT", source)
        cameras[int(tokens[0])] = (intrinsics_from([fx, fy, cx, cy], source), (int(size[0]), int(size[1])))
    return cameras


def _colmap_images_dir(model: Path, images) -> Path:
    if images is not None:
        if not Path(images).is_dir():
            raise ValueError(f"`images` {images} is not a folder")
        return Path(images)
    for folder in (model, model.parent, model.parent.parent):
        if (folder / "images").is_dir():
            return folder / "images"
    raise ValueError(f"COLMAP model {model}: no images/ folder in it or the two folders above; pass `images`")


def read_colmap(model, images=None) -> list[PosedPhoto]:
    """The registered images of a COLMAP text model (``cameras.txt``, ``images.txt``).

    In ``images.txt`` each image takes two lines, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``
    and its 2D points (``X Y POINT3D_ID`` triples, possibly none); a line whose token count is a
    multiple of 3 is a points line.
    """
    model = Path(model)
    cameras = read_colmap_cameras(model / "cameras.txt")
    folder = _colmap_images_dir(model, images)
    images_path = model / "images.txt"
    photos = []
    for number, tokens in _data_lines(images_path):
        if len(tokens) % 3 == 0:
            continue  # the 2D points of the image above
        source = f"{images_path}:{number}"
        if len(tokens) < 10:
            raise ValueError(
                f"{source}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {' '.join(tokens)!r}"
            )
        camera_id = int(tokens[8])
        if camera_id not in cameras:
            raise ValueError(
                f"{source}: camera {camera_id} is not in {model / 'cameras.txt'} (cameras: {sorted(cameras)})"
            )
        K, size = cameras[camera_id]
        path = folder / " ".join(tokens[9:])
        found = image_size(path, source)
        if found != size:
            raise ValueError(
                f"{source}: image {path} is {found[0]}x{found[1]}, but camera {camera_id} is {size[0]}x{size[1]}"
            )
        photos.append(PosedPhoto(path, rotation_from_quaternion(tokens[1:5], source), None, K, None, source))
    return photos


# ----------------------------------------------------------------------------- JSON / CSV table


def _table_rows(path: Path) -> list[tuple[dict, int]]:
    if path.suffix.lower() == ".json":
        rows = [(value, line) for _, value, line in json_entries(path)]
        for value, line in rows:
            if not isinstance(value, dict):
                raise ValueError(f"{path}:{line}: expected an object with an `image` key, got {value!r}")
        return rows
    if not path.is_file():
        raise ValueError(f"missing file {path}")
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        rows = []
        for row in reader:
            if None in row:
                raise ValueError(f"{path}:{reader.line_num}: more cells than the header has columns")
            rows.append(
                ({k.strip(): v.strip() for k, v in row.items() if v is not None and v.strip()}, reader.line_num)
            )
        return rows


def read_table(path, convention: str = conventions.DEFAULT) -> list[PosedPhoto]:
    """The photos of a ``.json``/``.csv`` table (see the module docstring); rotations in ``convention``."""
    path = Path(path)
    photos = []
    for row, line in _table_rows(path):
        source = f"{path}:{line}"
        unknown = set(row) - {"image", "R", "quaternion", "box", "K", "mask"}
        if unknown:
            raise ValueError(f"{source}: unknown columns {sorted(unknown)}")
        if "image" not in row or ("R" in row) == ("quaternion" in row):
            raise ValueError(f"{source}: every photo needs `image` and exactly one of `R` and `quaternion`")
        R = rotation_from(row["R"], source) if "R" in row else rotation_from_quaternion(row["quaternion"], source)
        box = tuple(_numbers(row["box"], 4, "box", source)) if "box" in row else None
        K = intrinsics_from(row["K"], source) if "K" in row else None
        mask = path.parent / row["mask"] if "mask" in row else None
        photos.append(
            PosedPhoto(path.parent / row["image"], conventions.to_opencv(R, convention), box, K, mask, source)
        )
    return photos


# ----------------------------------------------------------------------------- crops


def default_intrinsics(width: int, height: int) -> np.ndarray:
    """K assumed when a photo has none: principal point at the image centre, focal length
    ``max(width, height)`` (a field of view of about 53 degrees across the longer side)."""
    focal = float(max(width, height))
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def read_rgb(path: Path, source: str) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{source}: cannot read image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_mask(path: Path, source: str) -> np.ndarray:
    import cv2

    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise ValueError(f"{source}: cannot read mask {path}")
    return mask > 127


def object_box(photo: PosedPhoto, width: int, height: int, mask: np.ndarray | None) -> list[float]:
    """[x, y, w, h] of the object: the photo's box, else its mask's, else the whole image."""
    if photo.box is not None:
        x0, y0, x1, y1 = photo.box
        return [x0, y0, x1 - x0, y1 - y0]
    if mask is not None:
        box = crops.mask_box(mask)
        if box is None:
            raise ValueError(f"{photo.source}: mask {photo.mask} is empty")
        return box
    return [0.0, 0.0, float(width), float(height)]


def cut_crop(photo: PosedPhoto, crop_size: int, margin: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The square crop (crop_size, crop_size, 3) uint8 of the photo's object, on black where it has
    a mask (as the default's segmenter would set it), and its ``R_ray`` (3, 3).

    The crop is the *crop camera's* view (``crop_camera.cut_view``, perspective-warped): an
    off-centre box is seen as a camera turned onto the ray through its centre would see it, so its
    rotation is ``R_ray^T @ R`` and a prediction ``R_crop`` for it means ``R_ray @ R_crop`` in the
    photo's camera. Without K, the principal point is the image centre and the focal length
    ``max(width, height)`` (:func:`default_intrinsics`)."""
    from effgrot_jax import crop_camera

    rgb = read_rgb(photo.image, photo.source)
    height, width = rgb.shape[:2]
    mask = None if photo.mask is None else read_mask(photo.mask, photo.source)
    if mask is not None:
        rgb = np.where(mask[..., None], rgb, 0).astype(np.uint8)
    K = default_intrinsics(width, height) if photo.K is None else photo.K
    return crop_camera.cut_view(rgb, object_box(photo, width, height, mask), crop_size, margin, K)


def load_posed_views(
    photos: list[PosedPhoto], crop_size: int, margin: float = 0.1, name: str = "object"
) -> ObjectViews:
    """The photos' crops (V, S, S, 3) uint8 and their crop cameras' rotations ``R_ray^T R`` (V, 3, 3)
    float32 as ObjectViews (no masks)."""
    cut = [cut_crop(photo, crop_size, margin) for photo in photos]
    images = np.stack([crop for crop, _ in cut])
    rotations = np.stack([R_ray.T @ photo.rotation for (_, R_ray), photo in zip(cut, photos)]).astype(np.float32)
    return ObjectViews(name=name, images=images, rotations=rotations, masks=None)
