"""A render job: settings, the object list, the per-object work and the resumable worker pool."""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import multiprocessing
import os
import platform
import signal
import time
from pathlib import Path

import numpy as np

from data_gen import cameras, meshes, procedural, procedural_v2, procedural_v3, render, writer

_SPLITS = ("train", "val", "test")
PROCEDURAL_VERSIONS = (1, 2, 3)  # data_gen/procedural.py, procedural_v2.py, procedural_v3.py
_SPLIT_STREAM = 0x5D117  # seeds the split permutation, apart from every object's stream
_VIEW_STREAM = 0x71E35  # with --view-seed, keys an object's views apart from its default ones
_MANIFEST_INTERVAL_S = 5.0
_MAX_CRASHES = 2  # an object in flight during this many worker crashes is recorded as failed


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything that determines the output bytes (``--workers`` does not)."""

    size: int = 64
    views: int = 100
    render_size: int = 0  # 0: twice ``size``
    elevation: tuple[float, float] = (-10.0, 80.0)
    roll: float = 0.0
    distance: float = 3.0
    distance_jitter: float = 0.1
    margin: float = 0.1
    up_axis: str = "z"
    procedural: int = 0
    procedural_version: int = 2
    texture_photos: str | None = None  # photographic textures of versions 2 and 3; None: scikit-image's train photos
    sphere_fraction: float = 0.0  # objects (chosen by seed) viewed over the whole sphere with roll
    sphere_roll: float = 30.0
    meshes: str | None = None
    backgrounds: str | None = None
    builtin_backgrounds: bool = False
    split_fractions: tuple[float, float, float] = (0.9, 0.05, 0.05)
    view_seed: int | None = None  # other views of the seed's objects: their cameras, lights and backgrounds follow it

    @property
    def full_render_size(self) -> int:
        return self.render_size or 2 * self.size

    def validate(self) -> None:
        """Raises ValueError naming the bad option, before any work starts."""
        if self.size < 8:
            raise ValueError(f"--size must be at least 8, got {self.size}")
        if self.views < 1:
            raise ValueError(f"--views must be at least 1, got {self.views}")
        if self.render_size and self.render_size < self.size:
            raise ValueError(f"--render-size ({self.render_size}) must be at least --size ({self.size})")
        lo, hi = self.elevation
        if not -90.0 <= lo < hi <= 90.0:
            raise ValueError(f"--elevation MIN MAX needs -90 <= MIN < MAX <= 90, got {lo} {hi}")
        if not 0.0 <= self.roll <= 180.0:
            raise ValueError(f"--roll must be in [0, 180] degrees, got {self.roll}")
        if not 0.0 <= self.sphere_roll <= 180.0:
            raise ValueError(f"--sphere-roll must be in [0, 180] degrees, got {self.sphere_roll}")
        if not 0.0 <= self.sphere_fraction <= 1.0:
            raise ValueError(f"--sphere-fraction must be in [0, 1], got {self.sphere_fraction}")
        if self.procedural_version not in PROCEDURAL_VERSIONS:
            *earlier, last = PROCEDURAL_VERSIONS
            choices = f"{', '.join(map(str, earlier))} or {last}"
            raise ValueError(f"--procedural-version must be {choices}, got {self.procedural_version}")
        if self.texture_photos is not None and not Path(self.texture_photos).is_dir():
            raise ValueError(f"--texture-photos: {self.texture_photos} is not a folder")
        if not 0.0 <= self.distance_jitter < 1.0 or self.distance * (1.0 - self.distance_jitter) <= 1.0:
            raise ValueError(
                f"--distance {self.distance} with --distance-jitter {self.distance_jitter} "
                "must keep the camera outside the unit sphere (distance * (1 - jitter) > 1)"
            )
        if not 0.0 <= self.margin <= 1.0:
            raise ValueError(f"--margin must be in [0, 1], got {self.margin}")
        if self.up_axis not in ("x", "y", "z"):
            raise ValueError(f"--up-axis must be x, y or z, got {self.up_axis!r}")
        if (self.procedural > 0) == (self.meshes is not None):
            raise ValueError("give exactly one of --procedural N (N > 0) and --meshes DIR")
        fractions = np.asarray(self.split_fractions, float)
        if fractions.shape != (3,) or np.any(fractions < 0) or abs(fractions.sum() - 1.0) > 1e-6:
            raise ValueError(f"--split-fractions needs 3 non-negative numbers summing to 1, got {self.split_fractions}")
        if self.backgrounds is not None and not Path(self.backgrounds).is_dir():
            raise ValueError(f"--backgrounds: {self.backgrounds} is not a folder")

    def to_json(self) -> dict:
        data = dataclasses.asdict(self)
        data["render_size"] = self.full_render_size
        if self.view_seed is None:  # absent: manifests written before it resume
            del data["view_seed"]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    name: str
    source: str
    stream: int  # with the seed, keys the object's random numbers (not the worker order)


def list_objects(settings: Settings) -> list[ObjectSpec]:
    """The objects the settings ask for, in a fixed order."""
    if settings.procedural:
        return [ObjectSpec(f"proc_{i:06d}", f"procedural:{i}", i) for i in range(settings.procedural)]
    return [
        ObjectSpec(name, str(path), int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little"))
        for name, path in meshes.find_meshes(settings.meshes)
    ]


def assign_splits(names: list[str], fractions: tuple[float, float, float], seed: int) -> dict[str, str]:
    """train/val/test by object, deterministic from the seed; counts rounded from the fractions."""
    n = len(names)
    n_val, n_test = round(fractions[1] * n), round(fractions[2] * n)
    n_train = n - n_val - n_test
    if n_train < 0:  # rounding both up
        n_test += n_train
        n_train = 0
    order = np.random.default_rng([seed, _SPLIT_STREAM]).permutation(n)
    labels = np.repeat(_SPLITS, [n_train, n_val, n_test])
    return {names[i]: str(labels[rank]) for rank, i in enumerate(order)}


def object_rngs(seed: int, spec: ObjectSpec, view_seed: int | None = None) -> dict[str, np.random.Generator]:
    """The object's generators; with ``view_seed``, its views' (cameras, lights, backgrounds) follow it instead."""
    # Children of a SeedSequence do not depend on how many are spawned: adding streams keeps the old ones.
    streams = np.random.SeedSequence([seed, spec.stream]).spawn(5)
    names = ("geometry", "cameras", "lights", "backgrounds", "view_mode")
    rngs = {k: np.random.default_rng(s) for k, s in zip(names, streams)}
    if view_seed is not None:
        views = np.random.SeedSequence([seed, spec.stream, _VIEW_STREAM, view_seed]).spawn(3)
        rngs.update({k: np.random.default_rng(s) for k, s in zip(("cameras", "lights", "backgrounds"), views)})
    return rngs


def view_mode(settings: Settings, seed: int, spec: ObjectSpec) -> str:
    """'sphere' for a ``--sphere-fraction`` share of the objects (by seed), else 'tabletop'."""
    return "sphere" if object_rngs(seed, spec)["view_mode"].random() < settings.sphere_fraction else "tabletop"


_texture_photo_pool: dict[str, list[np.ndarray]] = {}  # per process: loaded once, used for every object


def _texture_photos(settings: Settings) -> list[np.ndarray]:
    from effgrot_jax import backgrounds, photos

    folder = settings.texture_photos or str(photos.photo_dir("train"))
    if folder not in _texture_photo_pool:
        _texture_photo_pool[folder] = backgrounds.load_backgrounds(folder, max_side=160)
    return _texture_photo_pool[folder]


def load_object(settings: Settings, seed: int, spec: ObjectSpec):
    """(geometry for :func:`render.to_pyrender_mesh`, centre (3,), radius) of one object, normalised."""
    if settings.procedural:
        rng = object_rngs(seed, spec)["geometry"]
        if settings.procedural_version == 1:
            return procedural.make_object(rng), np.zeros(3), 1.0
        generator = procedural_v2 if settings.procedural_version == 2 else procedural_v3
        return generator.make_object(rng, _texture_photos(settings)), np.zeros(3), 1.0
    return meshes.load_mesh(spec.source)


_background_pool: dict[str, list[np.ndarray]] = {}  # per process: loaded once, used for every object


def _backgrounds(settings: Settings, rng: np.random.Generator, n: int) -> np.ndarray | None:
    from effgrot_jax import backgrounds

    if settings.backgrounds is not None:
        if settings.backgrounds not in _background_pool:
            _background_pool[settings.backgrounds] = backgrounds.load_backgrounds(settings.backgrounds)
        return backgrounds.random_crops(rng, _background_pool[settings.backgrounds], n, settings.size)
    if settings.builtin_backgrounds:
        return backgrounds.builtin_backgrounds(rng, n, settings.size)
    return None


def render_crops(settings: Settings, geometry, R: np.ndarray, t: np.ndarray, lights_rng: np.random.Generator):
    """Renders ``geometry`` (see :func:`load_object`) from cameras R (V, 3, 3), t (V, 3) and crops each
    view around its mask as data_gen's views are cropped: (RGBA crops (V, size, size, 4) uint8 on
    black, K (3, 3) of the full render, crop boxes (V, 4) [x0, y0, x1, y1])."""
    size = settings.full_render_size
    K = cameras.intrinsics(size, settings.distance * (1.0 - settings.distance_jitter))
    rgb, mask = render.render_views(
        render.to_pyrender_mesh(geometry), R, t, K, render.sample_lights(lights_rng, len(R)), size
    )
    boxes = writer.crop_boxes(mask, settings.margin)
    return np.stack([writer.crop_rgba(rgb[v], mask[v], boxes[v], settings.size) for v in range(len(R))]), K, boxes


def render_object(settings: Settings, seed: int, spec: ObjectSpec, objects_dir: Path) -> dict:
    """Renders and writes one object. Returns ``{"name", "num_views"}`` or ``{"name", "error"}``."""
    try:
        geometry, centre, radius = load_object(settings, seed, spec)
        rngs = object_rngs(seed, spec, settings.view_seed)
        mode = view_mode(settings, seed, spec)
        elevation, roll = (
            ((-90.0, 90.0), settings.sphere_roll) if mode == "sphere" else (settings.elevation, settings.roll)
        )
        R, t = cameras.sample_views(
            rngs["cameras"],
            settings.views,
            elevation,
            roll,
            settings.distance,
            settings.distance_jitter,
            settings.up_axis,
        )
        crops, K, boxes = render_crops(settings, geometry, R, t, rngs["lights"])
        size = settings.full_render_size
        files = {f"views/{v:04d}.png": writer.encode_png(crops[v]) for v in range(len(R))}
        backgrounds = _backgrounds(settings, rngs["backgrounds"], len(R))
        if backgrounds is not None:
            from effgrot_jax.backgrounds import composite

            composited = composite(crops[..., :3], crops[..., 3].astype(np.float32) / 255.0, backgrounds)
            files.update({f"views_bg/{v:04d}.png": writer.encode_png(composited[v]) for v in range(len(R))})
        arrays = {
            "R": R,
            "t": t,
            "K": np.broadcast_to(K, (len(R), 3, 3)),
            "crop_box": boxes,
            "render_size": np.int64(size),
            "object_centre": centre,
            "object_radius": np.float64(radius),
        }
        writer.write_folder_atomic(objects_dir / spec.name, files, arrays)
        return {"name": spec.name, "num_views": len(R), "views": mode}
    except Exception as error:  # noqa: BLE001 - any failure of one object is recorded, the run goes on
        return {"name": spec.name, "error": f"{type(error).__name__}: {error}"}


def _worker_init() -> None:
    if hasattr(signal, "SIGKILL") and platform.system() == "Linux":
        import ctypes

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the parent


def versions() -> dict[str, str]:
    import cv2
    import pyrender
    import trimesh

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "trimesh": trimesh.__version__,
        "pyrender": pyrender.__version__,
        "opencv": cv2.__version__,
        "gl_platform": os.environ.get("PYOPENGL_PLATFORM", ""),
    }


class _Manifest:
    """The root manifest, rewritten atomically (at most every few seconds, and at the end)."""

    def __init__(self, path: Path, settings: Settings, seed: int, specs: list[ObjectSpec], splits: dict[str, str]):
        self.path, self.specs, self.splits = path, specs, splits
        self.header = {
            "format": writer.FORMAT,
            "format_version": writer.FORMAT_VERSION,
            "settings": settings.to_json(),
            "seed": seed,
            "versions": versions(),
        }
        self.results: dict[str, dict] = {}
        self.last_write = 0.0

    def check_resumable(self) -> None:
        if not self.path.exists():
            return
        old = json.loads(self.path.read_text())
        for key in ("format", "format_version", "settings", "seed"):
            if old.get(key) != self.header[key]:
                raise ValueError(
                    f"--out {self.path.parent} holds a render with another {key} "
                    f"({old.get(key)!r}); use a new --out folder to render these settings"
                )

    def data(self, complete: bool) -> dict:
        objects, failed = [], []
        for spec in self.specs:
            result = self.results.get(spec.name)
            if result is None:
                continue
            if "error" in result:
                failed.append({"name": spec.name, "source": spec.source, "error": result["error"]})
            else:
                objects.append(
                    {
                        "name": spec.name,
                        "source": spec.source,
                        "split": self.splits[spec.name],
                        "num_views": result["num_views"],
                        "views": result["views"],
                    }
                )
        return {**self.header, "complete": complete, "objects": objects, "failed": failed}

    def write(self, complete: bool = False, force: bool = False) -> None:
        if force or complete or time.monotonic() - self.last_write > _MANIFEST_INTERVAL_S:
            writer.write_json_atomic(self.path, self.data(complete))
            self.last_write = time.monotonic()


def _run_pool(settings, seed, pending, objects_dir, workers, on_result) -> None:
    """Renders ``pending`` specs on ``workers`` spawned processes, at most one object each in flight,
    so a crashed worker points at the objects it was rendering."""
    queue, crashes = list(reversed(pending)), {}
    context = multiprocessing.get_context("spawn")
    while queue:
        with cf.ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init) as pool:
            in_flight: dict[cf.Future, ObjectSpec] = {}
            broken = False
            while (queue or in_flight) and not broken:
                while queue and len(in_flight) < workers:
                    spec = queue.pop()
                    in_flight[pool.submit(render_object, settings, seed, spec, objects_dir)] = spec
                done, _ = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
                for future in done:
                    spec = in_flight.pop(future)
                    try:
                        on_result(future.result())
                    except cf.process.BrokenProcessPool:
                        broken = True
                        in_flight[future] = spec
            for spec in in_flight.values():  # after a crash: retry, or give up on repeat offenders
                crashes[spec.name] = crashes.get(spec.name, 0) + 1
                if crashes[spec.name] >= _MAX_CRASHES:
                    on_result({"name": spec.name, "error": "the render worker crashed on this object"})
                else:
                    queue.append(spec)


def run(settings: Settings, seed: int, out: str | Path, workers: int = 1, progress: bool = True) -> dict:
    """Renders (or resumes rendering) the dataset into ``out``; returns the final manifest.

    Objects already in ``out/objects`` are kept (they were renamed into place complete); a
    rerun of the same command therefore resumes and ends byte-identical to an uninterrupted run.
    """
    from tqdm import tqdm

    settings.validate()
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    specs = list_objects(settings)
    splits = assign_splits([s.name for s in specs], settings.split_fractions, seed)
    render.choose_gl_platform()
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one llvmpipe thread per worker process
    out = Path(out)
    objects_dir = out / "objects"
    objects_dir.mkdir(parents=True, exist_ok=True)
    manifest = _Manifest(out / "manifest.json", settings, seed, specs, splits)
    manifest.check_resumable()
    writer.remove_partial_writes([objects_dir], [manifest.path])
    pending = []
    for spec in specs:
        if (objects_dir / spec.name).is_dir():
            manifest.results[spec.name] = {
                "name": spec.name,
                "num_views": settings.views,
                "views": view_mode(settings, seed, spec),
            }
        else:
            pending.append(spec)
    manifest.write(force=True)
    bar = tqdm(
        total=len(specs) * settings.views,
        initial=(len(specs) - len(pending)) * settings.views,
        unit="view",
        disable=not progress,
        smoothing=0.1,
    )

    def on_result(result: dict) -> None:
        manifest.results[result["name"]] = result
        if "error" in result:
            tqdm.write(f"skipped {result['name']}: {result['error']}")
        bar.update(settings.views)
        manifest.write()

    try:
        if workers == 1:
            for spec in pending:
                on_result(render_object(settings, seed, spec, objects_dir))
        else:
            _run_pool(settings, seed, pending, objects_dir, workers, on_result)
    finally:
        bar.close()
        manifest.write(force=True)
    final = manifest.data(complete=True)
    manifest.write(complete=True)
    return final
