"""A small BOP-format dataset from data_gen objects: full frames with the object anywhere in them.

    python -m data_gen render-bop --out DIR --procedural 8 --cylinders 1 --train-views 100 \
        --test-views 60 [--width 640 --height 480 --focal 320] [--backgrounds DIR] [--centred-twin DIR]

Every view starts as a training-style camera (``cameras.sample_views``: looking at the object's
centre from ``--distance`` radii, the same elevation and roll spread); the camera is then turned
about its own centre so the object lands at a random pixel of the frame (uniform over the
positions that keep the whole object inside, corners included): ``R = R_ray R_c``, ``t = R_ray t_c``
with ``R_ray = crop_camera.ray_rotation(K, (u, v))``. So the crop camera of a view is exactly its
centred camera, and ``--centred-twin DIR`` writes those same views, rendered centred, in the
data_gen renders format (objects named as in BOP, split ``test``, the test views only): the
same objects and views through ``--format bop`` and ``--format renders``. Lights turn with the
camera, so both see the object lit alike.

Output (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    DIR/camera.json                       {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"}
    DIR/models/models_info.json           {"<obj_id>": {"diameter", "min_x", ..., "size_z"[, "symmetries_continuous",
                                            "symmetries_discrete"]}}  (millimetres; plain cylinders are symmetric)
    DIR/models/obj_<obj_id:06d>.ply
    DIR/{train,test}/<obj_id:06d>/rgb/<im_id:06d>.png, mask_visib/<im_id:06d>_000000.png,
        scene_gt.json, scene_gt_info.json ("bbox_obj", "bbox_visib", "px_count_visib", "visib_fract"),
        scene_camera.json ("cam_K", "depth_scale")
    DIR/datagen_bop.json                  the settings and seed (a resumed run must match them)

One scene per object and split, one instance per image, the object wholly inside the frame and
unoccluded (``visib_fract`` 1). Scenes are written to a temporary folder and renamed into place:
rerunning the command resumes. Objects: ``--procedural N`` composites (``procedural.make_object``),
then ``--cylinders M`` plain single-colour cylinders (symmetric about their axis, and under the
flip that swaps their caps).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from data_gen import cameras, job, procedural, render, writer

MM_PER_RADIUS = 50.0  # objects are about 100 mm across, like LINEMOD's
_SPLIT_STREAMS = {"train": 1, "test": 2}
_TWIN_STREAM = 0xB0B


@dataclasses.dataclass(frozen=True)
class BopSettings:
    procedural: int = 8
    cylinders: int = 1
    train_views: int = 100
    test_views: int = 60
    width: int = 640
    height: int = 480
    focal: float = 320.0
    distance: float = 3.0
    distance_jitter: float = 0.1
    elevation: tuple[float, float] = (-10.0, 80.0)
    roll: float = 0.0
    backgrounds: str | None = None
    twin_size: int = 64
    margin: float = 0.1

    def validate(self) -> None:
        if self.procedural < 0 or self.cylinders < 0 or self.procedural + self.cylinders == 0:
            raise ValueError("--procedural N and --cylinders M must be >= 0 with N + M > 0")
        if self.train_views < 1 or self.test_views < 1:
            raise ValueError(f"--train-views and --test-views must be >= 1, got {self.train_views}, {self.test_views}")
        if self.width < 64 or self.height < 64:
            raise ValueError(f"--width and --height must be at least 64, got {self.width}x{self.height}")
        if not self.focal > 0:
            raise ValueError(f"--focal must be positive, got {self.focal}")
        if not 0.0 <= self.distance_jitter < 1.0 or self.distance * (1.0 - self.distance_jitter) <= 1.0:
            raise ValueError("--distance with --distance-jitter must keep the camera outside the unit sphere")
        radius_px = self.focal / np.sqrt((self.distance * (1.0 - self.distance_jitter)) ** 2 - 1.0)
        if 2.0 * radius_px + 4 > min(self.width, self.height):
            raise ValueError(
                f"at --focal {self.focal} and --distance {self.distance} the object ({2 * radius_px:.0f} px "
                f"across) does not fit a {self.width}x{self.height} frame: lower --focal"
            )
        lo, hi = self.elevation
        if not -90.0 <= lo < hi <= 90.0:
            raise ValueError(f"--elevation MIN MAX needs -90 <= MIN < MAX <= 90, got {lo} {hi}")
        if not 0.0 <= self.roll <= 180.0:
            raise ValueError(f"--roll must be in [0, 180] degrees, got {self.roll}")
        if self.backgrounds is not None and not Path(self.backgrounds).is_dir():
            raise ValueError(f"--backgrounds: {self.backgrounds} is not a folder")

    @property
    def K(self) -> np.ndarray:
        return np.array(
            [[self.focal, 0.0, (self.width - 1) / 2.0], [0.0, self.focal, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


# ----------------------------------------------------------------------------- objects


def plain_cylinder(rng: np.random.Generator) -> list[procedural.Part]:
    """One single-colour cylinder (axis z), scaled to the unit sphere: symmetric about z and under
    the cap-swapping flip ``diag(1, -1, -1)``, in shape and texture alike."""
    import trimesh

    mesh = trimesh.creation.cylinder(radius=0.5, height=rng.uniform(0.6, 1.4), sections=64)
    mesh.apply_scale(1.0 / np.linalg.norm(mesh.vertices, axis=1).max())
    faces = mesh.faces
    face_normals = mesh.face_normals[:, None, :]
    # The side is smooth-shaded with radial normals (a round cylinder, not a 64-gon), the caps flat.
    side = np.abs(face_normals[..., 2]) < 0.5
    normals = np.where(side[..., None], mesh.vertices[faces] * [1.0, 1.0, 0.0], face_normals)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    colour = rng.uniform(60, 230, 3).astype(np.uint8)
    return [
        procedural.Part(
            positions=mesh.vertices[faces].reshape(-1, 3).astype(np.float32),
            normals=normals.reshape(-1, 3).astype(np.float32),
            uvs=np.full((faces.size, 2), 0.5, np.float32),
            texture=np.broadcast_to(colour, (procedural.TEXTURE_SIZE,) * 2 + (3,)).copy(),
            roughness=0.7,
        )
    ]


CYLINDER_SYMMETRIES = {
    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
}


def object_list(settings: BopSettings, seed: int) -> list[tuple[int, list, dict]]:
    """``[(obj_id, parts, symmetries)]``: procedural composites first, then plain cylinders."""
    objects = []
    for i in range(settings.procedural + settings.cylinders):
        rng = np.random.default_rng([seed, i])
        if i < settings.procedural:
            objects.append((i + 1, procedural.make_object(rng), {}))
        else:
            objects.append((i + 1, plain_cylinder(rng), CYLINDER_SYMMETRIES))
    return objects


def model_info(parts: list, symmetries: dict) -> dict:
    """The object's ``models_info.json`` entry in millimetres (diameter: the largest vertex distance)."""
    import trimesh

    points = np.concatenate([p.positions for p in parts]).astype(np.float64) * MM_PER_RADIUS
    hull = trimesh.convex.convex_hull(points).vertices  # the farthest pair lies on the hull
    diameter = np.linalg.norm(hull[:, None] - hull[None], axis=-1).max()
    lo, hi = points.min(0), points.max(0)
    return {
        "diameter": float(diameter),
        **{f"min_{a}": float(v) for a, v in zip("xyz", lo)},
        **{f"size_{a}": float(v) for a, v in zip("xyz", hi - lo)},
        **symmetries,
    }


# ----------------------------------------------------------------------------- views


def place_views(rng: np.random.Generator, settings: BopSettings, points: np.ndarray, num_views: int):
    """Training-style cameras turned so the object lands anywhere in the frame.

    Returns R (V, 3, 3), t (V, 3) of the full frame (object units), the centred cameras
    R_c, t_c and R_ray (V, 3, 3) with ``R = R_ray R_c``, ``t = R_ray t_c``.
    """
    from effgrot_jax.crop_camera import ray_rotation

    R_c, t_c = cameras.sample_views(
        rng, num_views, settings.elevation, settings.roll, settings.distance, settings.distance_jitter
    )
    K = settings.K
    R_ray = np.zeros_like(R_c)
    for v in range(num_views):
        for _ in range(1000):  # rejection sampling of the object's pixel position
            uv = rng.uniform([0.0, 0.0], [settings.width - 1.0, settings.height - 1.0])
            candidate = ray_rotation(K, uv)
            pixels = cameras.project(points, (candidate @ R_c[v])[None], (candidate @ t_c[v])[None], K[None])[0]
            if (
                pixels.min() >= 2
                and pixels[:, 0].max() <= settings.width - 3
                and pixels[:, 1].max() <= settings.height - 3
            ):
                R_ray[v] = candidate
                break
        else:
            raise ValueError("no pixel position keeps the object inside the frame: lower --focal")
    R = R_ray @ R_c
    t = np.einsum("vij,vj->vi", R_ray, t_c)
    return R, t, R_c, t_c, R_ray


def _turn_lights(lights: dict, R_ray: np.ndarray) -> dict:
    """Lights given in the centred cameras' axes, in the turned cameras' axes (same object-relative light)."""
    turned = dict(lights)
    for key in ("key_direction", "fill_direction"):
        turned[key] = np.einsum("vij,vj->vi", R_ray, lights[key])
    return turned


def render_frames(mesh, settings: BopSettings, R, t, lights) -> tuple[np.ndarray, np.ndarray]:
    """Full frames (V, H, W, 3) uint8 and masks (V, H, W): rendered square, the frame cut out of it."""
    side = max(settings.width, settings.height)
    dx, dy = (side - settings.width) // 2, (side - settings.height) // 2
    K_square = settings.K + np.array([[0, 0, dx], [0, 0, dy], [0, 0, 0]])
    rgb, mask = render.render_views(mesh, R, t, K_square, lights, side)
    return rgb[:, dy : dy + settings.height, dx : dx + settings.width], mask[
        :, dy : dy + settings.height, dx : dx + settings.width
    ]


def _with_backgrounds(rng, settings: BopSettings, pool, rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    from effgrot_jax import backgrounds

    side = max(settings.width, settings.height)
    photos = backgrounds.random_crops(rng, pool, len(rgb), side)[:, : settings.height, : settings.width]
    return backgrounds.composite(rgb, mask.astype(np.float32), np.ascontiguousarray(photos))


def _box(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def scene_files(obj_id: int, frames, masks, R, t, K) -> dict[str, bytes]:
    """The files of one BOP scene (relative path -> bytes); t in object units, written in mm."""
    gt, info, camera, files = {}, {}, {}, {}
    for v in range(len(R)):
        files[f"rgb/{v:06d}.png"] = writer.encode_png(frames[v])
        files[f"mask_visib/{v:06d}_000000.png"] = writer.encode_png(
            np.repeat(masks[v, ..., None] * np.uint8(255), 3, -1)
        )
        box = _box(masks[v])
        gt[str(v)] = [
            {"cam_R_m2c": R[v].reshape(-1).tolist(), "cam_t_m2c": (t[v] * MM_PER_RADIUS).tolist(), "obj_id": obj_id}
        ]
        info[str(v)] = [
            {
                "bbox_obj": box,
                "bbox_visib": box,
                "px_count_all": int(masks[v].sum()),
                "px_count_visib": int(masks[v].sum()),
                "visib_fract": 1.0,
            }
        ]
        camera[str(v)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}
    for name, data in (("scene_gt", gt), ("scene_gt_info", info), ("scene_camera", camera)):
        files[f"{name}.json"] = json.dumps(data).encode()
    return files


def _twin_files(parts, settings: BopSettings, R_c, t_c, lights_rng) -> tuple[dict, dict]:
    """The centred renders of the views, rendered, cropped and stored as data_gen's renders format
    writes an object (``job.render_crops``); ``lights_rng`` draws the same lights as the frames'."""
    crop_settings = job.Settings(
        size=settings.twin_size,
        distance=settings.distance,
        distance_jitter=settings.distance_jitter,
        margin=settings.margin,
        procedural=1,
    )
    crops, K, boxes = job.render_crops(crop_settings, parts, R_c, t_c, lights_rng)
    files = {f"views/{v:04d}.png": writer.encode_png(c) for v, c in enumerate(crops)}
    arrays = {
        "R": R_c,
        "t": t_c,
        "K": np.broadcast_to(K, (len(R_c), 3, 3)),
        "crop_box": boxes,
        "render_size": np.int64(crop_settings.full_render_size),
        "object_centre": np.zeros(3),
        "object_radius": np.float64(1.0),
    }
    return files, arrays


# ----------------------------------------------------------------------------- the run


def _check_resumable(out: Path, header: dict) -> None:
    path = out / "datagen_bop.json"
    if path.is_file() and json.loads(path.read_text()) != header:
        raise ValueError(f"--out {out} holds a BOP render with other settings or seed; use a new folder")
    out.mkdir(parents=True, exist_ok=True)
    writer.write_json_atomic(path, header)


def _remove_partial_writes(out: Path, twin) -> None:
    """What a killed run left half-written in ``out`` (and ``twin``): scene folders, meshes, JSON files."""
    folders = [out / "train", out / "test", out / "models"]
    files = [out / "datagen_bop.json", out / "camera.json", out / "models" / "models_info.json"]
    if twin is not None:
        folders.append(Path(twin) / "objects")
        files.append(Path(twin) / "manifest.json")
    writer.remove_partial_writes(folders, files)


def run(settings: BopSettings, seed: int, out, twin=None, progress: bool = True) -> dict:
    """Renders (or resumes) the dataset into ``out`` (and the centred twin into ``twin``); returns
    ``{"objects": number, "frames": number written now}``."""
    from tqdm import tqdm

    settings.validate()
    out = Path(out)
    header = {"settings": settings.to_json(), "seed": seed}
    _check_resumable(out, header)
    _remove_partial_writes(out, twin)
    pool = None
    if settings.backgrounds is not None:
        from effgrot_jax import backgrounds

        pool = backgrounds.load_backgrounds(settings.backgrounds)
    render.choose_gl_platform()
    objects = object_list(settings, seed)
    infos, twin_entries, written = {}, [], 0
    total = len(objects) * (settings.train_views + settings.test_views)
    bar = tqdm(total=total, unit="frame", disable=not progress)
    for obj_id, parts, symmetries in objects:
        infos[str(obj_id)] = model_info(parts, symmetries)
        mesh = render.to_pyrender_mesh(parts)
        points = np.concatenate([p.positions for p in parts]).astype(np.float64)
        for split, num_views in (("train", settings.train_views), ("test", settings.test_views)):
            rng = np.random.default_rng([seed, obj_id, _SPLIT_STREAMS[split]])
            R, t, R_c, t_c, R_ray = place_views(rng, settings, points, num_views)
            twin_lights_rng = copy.deepcopy(rng)  # the twin draws the same lights
            lights = render.sample_lights(rng, num_views)
            scene = out / split / f"{obj_id:06d}"
            if not scene.is_dir():
                frames, masks = render_frames(mesh, settings, R, t, _turn_lights(lights, R_ray))
                if pool is not None:
                    frames = _with_backgrounds(rng, settings, pool, frames, masks)
                writer.write_folder_atomic(scene, scene_files(obj_id, frames, masks, R, t, settings.K))
                written += num_views
            bar.update(num_views)
            if twin is not None and split == "test":
                twin_entries.append(_write_twin(Path(twin), parts, settings, obj_id, R_c, t_c, twin_lights_rng))
        _write_file_once(out / "models" / f"obj_{obj_id:06d}.ply", _ply_bytes(parts))
    bar.close()
    writer.write_json_atomic(out / "models" / "models_info.json", infos)
    K = settings.K
    writer.write_json_atomic(
        out / "camera.json",
        {
            "fx": K[0, 0],
            "fy": K[1, 1],
            "cx": K[0, 2],
            "cy": K[1, 2],
            "width": settings.width,
            "height": settings.height,
            "depth_scale": 1.0,
        },
    )
    if twin is not None:
        writer.write_json_atomic(
            Path(twin) / "manifest.json",
            {
                "format": writer.FORMAT,
                "format_version": writer.FORMAT_VERSION,
                "complete": True,
                "settings": {**settings.to_json(), "centred_twin_of": str(out)},
                "seed": seed,
                "objects": twin_entries,
                "failed": [],
            },
        )
    return {"objects": len(objects), "frames": written}


def _write_twin(twin: Path, parts, settings, obj_id, R_c, t_c, lights_rng) -> dict:
    name = f"obj_{obj_id:06d}"
    if not (twin / "objects" / name).is_dir():
        files, arrays = _twin_files(parts, settings, R_c, t_c, lights_rng)
        (twin / "objects").mkdir(parents=True, exist_ok=True)
        writer.write_folder_atomic(twin / "objects" / name, files, arrays)
    return {"name": name, "source": f"bop:{obj_id}", "split": "test", "num_views": len(R_c)}


def _ply_bytes(parts) -> bytes:
    import trimesh

    points = np.concatenate([p.positions for p in parts]).astype(np.float64) * MM_PER_RADIUS
    mesh = trimesh.Trimesh(vertices=points, faces=np.arange(len(points)).reshape(-1, 3), process=True)
    return mesh.export(file_type="ply")


def _write_file_once(path: Path, data: bytes) -> None:
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{writer.TMP_PREFIX}{path.name}-{os.getpid()}")
        tmp.write_bytes(data)
        os.replace(tmp, path)


# ----------------------------------------------------------------------------- command line


def add_parser(commands) -> None:
    """The ``render-bop`` subcommand of ``python -m data_gen``."""
    d = BopSettings()
    p = commands.add_parser("render-bop", help="render a small BOP-format dataset of full frames (resumes)")
    p.add_argument("--out", required=True, help="BOP dataset root to write")
    p.add_argument("--procedural", type=int, default=d.procedural, help="procedural composites (default %(default)s)")
    p.add_argument("--cylinders", type=int, default=d.cylinders, help="plain symmetric cylinders (default %(default)s)")
    p.add_argument(
        "--train-views", type=int, default=d.train_views, help="views per object in train (default %(default)s)"
    )
    p.add_argument(
        "--test-views", type=int, default=d.test_views, help="views per object in test (default %(default)s)"
    )
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--focal", type=float, default=d.focal, help="focal length in pixels (default %(default)s)")
    p.add_argument("--distance", type=float, default=d.distance, help="camera distance in object radii (default 3)")
    p.add_argument("--distance-jitter", type=float, default=d.distance_jitter)
    p.add_argument("--elevation", type=float, nargs=2, default=d.elevation, metavar=("MIN", "MAX"))
    p.add_argument("--roll", type=float, default=d.roll, help="in-plane roll, uniform in +-ROLL degrees (default 0)")
    p.add_argument("--backgrounds", metavar="DIR", help="composite the frames on random crops of these photos")
    p.add_argument("--centred-twin", metavar="DIR", help="also write the test views, centred, in the renders format")
    p.add_argument("--twin-size", type=int, default=d.twin_size, help="crop size of the twin (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    settings = BopSettings(
        procedural=args.procedural,
        cylinders=args.cylinders,
        train_views=args.train_views,
        test_views=args.test_views,
        width=args.width,
        height=args.height,
        focal=args.focal,
        distance=args.distance,
        distance_jitter=args.distance_jitter,
        elevation=tuple(args.elevation),
        roll=args.roll,
        backgrounds=args.backgrounds,
        twin_size=args.twin_size,
    )
    result = run(settings, args.seed, args.out, args.centred_twin, progress=not args.no_progress)
    print(f"{result['objects']} objects, {result['frames']} frames rendered -> {args.out}")
    return 0
