"""The rotations that leave an object's views unchanged, found by rendering, written as BOP's
``models_info.json`` beside a data_gen folder's manifest (``effgrot_jax.symmetry`` reads it).

A rotation ``S`` of the object frame is a symmetry when the views of poses ``R @ S`` look like the
views of ``R``: over random cameras on the whole sphere (lights fixed to the camera, crops cut as
data_gen cuts them), their crops differ from the originals by less than the crops of poses
``tolerance_deg`` away do (each view turned by that angle about a random axis). The candidates are
turns by 360 k / n (n = 2..8) about the coordinate axes and the object's principal axes; an axis
about which every candidate and an incommensurate turn pass is a continuous symmetry (a surface of
revolution). The test reads pixels only, never a model: it marks what no image could tell apart,
such as a lego brick turned by 90 degrees. The default tolerance, 2 degrees, is strict: on the
dev meshes (experiments/dev_meshes.py) the lego brick's quarter turns score 0.06 of its threshold,
the half turns of nearly symmetric random_urdfs shapes 1.2-1.8 (they would pass at 5 degrees,
at 0.6-0.9 of that threshold), and of the 56 dev meshes only random_urdfs_700's half turn (0.94;
alike to the eye at 64 px) passes beside the brick.

    python -m data_gen symmetries --data DIR [--views 24] [--tolerance-deg 2]
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_gen import cameras, job, writer
from data_gen.procedural import Part
from effgrot_jax import symmetry
from effgrot_jax.datasets.renders import MODELS_INFO

ORDERS = (2, 3, 4, 5, 6, 8)
INCOMMENSURATE_DEG = 137.50776  # 360 / golden ratio^2: passes about an axis only if every turn does
SAME_AXIS_COS = np.cos(np.deg2rad(5.0))
DEFAULT_VIEWS, DEFAULT_TOLERANCE_DEG = 24, 2.0


def axis_rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """The rotation (3, 3) by ``angle_deg`` about the unit ``axis`` (3,)."""
    return symmetry.axis_rotations(axis, np.deg2rad([angle_deg]))[0]


def candidate_axes(geometry) -> list[np.ndarray]:
    """The coordinate axes and the principal axes of the geometry's vertices, without repeats."""
    points = np.concatenate([p.positions if isinstance(p, Part) else p.vertices for p in geometry])
    _, vectors = np.linalg.eigh(np.cov((points - points.mean(axis=0)).T))
    axes: list[np.ndarray] = []
    for axis in [*np.eye(3), *vectors.T]:
        if all(abs(axis @ a) < SAME_AXIS_COS for a in axes):
            axes.append(axis / np.linalg.norm(axis))
    return axes


def candidate_angles() -> list[float]:
    return sorted({round(360.0 * k / n, 6) for n in ORDERS for k in range(1, n)})


@dataclasses.dataclass
class ViewComparer:
    """Renders one object's crops from fixed cameras and compares them with the crops of turned poses."""

    settings: job.Settings
    geometry: object
    R: np.ndarray  # (V, 3, 3)
    t: np.ndarray  # (V, 3)
    seed: int

    def crops(self, R: np.ndarray) -> np.ndarray:
        lights = np.random.default_rng(self.seed)  # the same lights for every pose set
        crops, _, _ = job.render_crops(self.settings, self.geometry, R, self.t, lights)
        return crops.astype(np.float32) / 255.0

    def __post_init__(self):
        self.original = self.crops(self.R)

    def difference(self, R: np.ndarray) -> float:
        """Mean absolute RGBA difference of the crops at poses R (V, 3, 3) from the originals."""
        return float(np.abs(self.crops(R) - self.original).mean())


def find_symmetries(settings: job.Settings, geometry, views: int, tolerance_deg: float, seed: int) -> dict:
    """``{"symmetries_discrete": [16 floats, ...], "symmetries_continuous": [{"axis", "offset"}],
    "symmetry_check": {...}}`` of one object (BOP's models_info.json entry), by the module's test."""
    rng = np.random.default_rng(seed)
    R, t = cameras.sample_views(rng, views, (-90.0, 90.0), 180.0, settings.distance, 0.0, settings.up_axis)
    comparer = ViewComparer(settings, geometry, R, t, seed)
    turns = [axis_rotation(a / np.linalg.norm(a), tolerance_deg) for a in rng.normal(size=(views, 3))]
    threshold = comparer.difference(R @ np.stack(turns))
    discrete, continuous, scores = [], [], {}
    for i, axis in enumerate(candidate_axes(geometry)):
        passed = []
        for angle in [*candidate_angles(), INCOMMENSURATE_DEG]:
            S = axis_rotation(axis, angle)
            score = comparer.difference(R @ S)
            scores[f"axis {i} ({', '.join(f'{c:.3f}' for c in axis)}) at {angle:.1f}"] = round(score / threshold, 3)
            if score <= threshold:
                passed.append((angle, S))
        if len(passed) == len(candidate_angles()) + 1:
            continuous.append({"axis": axis.tolist(), "offset": [0.0, 0.0, 0.0]})
        else:
            discrete += [S for angle, S in passed if angle != INCOMMENSURATE_DEG]
    unique: list[np.ndarray] = []
    for S in discrete:  # a half turn about a principal axis that is also a coordinate axis
        if all(np.abs(S - u).max() > 1e-3 for u in unique):
            unique.append(S)
    as_4x4 = [np.pad(S, ((0, 1), (0, 1))) + np.diag([0.0, 0.0, 0.0, 1.0]) for S in unique]
    return {
        "symmetries_discrete": [m.reshape(-1).round(6).tolist() for m in as_4x4],
        "symmetries_continuous": continuous,
        "symmetry_check": {
            "views": views,
            "tolerance_deg": tolerance_deg,
            "seed": seed,
            "threshold": threshold,
            "score_over_threshold": scores,
        },
    }


def settings_of(manifest: dict) -> job.Settings:
    """The render settings a data_gen manifest records."""
    stored = manifest["settings"]
    fields = {f.name for f in dataclasses.fields(job.Settings)}
    return job.Settings(**{k: tuple(v) if isinstance(v, list) else v for k, v in stored.items() if k in fields})


def write_models_info(
    folder,
    views: int = DEFAULT_VIEWS,
    tolerance_deg: float = DEFAULT_TOLERANCE_DEG,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    """Finds the symmetries of every object of a data_gen folder into ``folder/models_info.json``,
    keyed by object name; objects already there (with the same check settings) are kept, and the
    file is rewritten atomically after each object, so an interrupted run resumes."""
    folder = Path(folder)
    if not 1 <= views:
        raise ValueError(f"--views must be at least 1, got {views}")
    if not 0 < tolerance_deg < 90:
        raise ValueError(f"--tolerance-deg must be in (0, 90), got {tolerance_deg}")
    manifest_path = folder / "manifest.json"
    if not manifest_path.is_file():
        raise ValueError(f"{folder} has no manifest.json: not a data_gen output folder")
    manifest = json.loads(manifest_path.read_text())
    settings = settings_of(manifest)
    specs = {s.name: s for s in job.list_objects(settings)}
    path = folder / MODELS_INFO
    info = json.loads(path.read_text()) if path.is_file() else {}
    check = {"views": views, "tolerance_deg": tolerance_deg, "seed": seed}
    names = [o["name"] for o in manifest["objects"]]
    for name in tqdm(names, desc="symmetries", disable=not progress):
        previous = info.get(name, {}).get("symmetry_check", {})
        if {k: previous.get(k) for k in check} == check:
            continue
        geometry, _, _ = job.load_object(settings, manifest["seed"], specs[name])
        info[name] = find_symmetries(settings, geometry, views, tolerance_deg, seed)
        writer.write_json_atomic(path, info)
    return path


def add_parser(commands) -> None:
    """The ``symmetries`` subcommand of ``python -m data_gen``."""
    p = commands.add_parser("symmetries", help="find the objects' symmetries of a rendered folder (resumes)")
    p.add_argument("--data", required=True, help="a data_gen render folder; writes DATA/models_info.json")
    p.add_argument("--views", type=int, default=DEFAULT_VIEWS, help="random cameras compared (default %(default)s)")
    p.add_argument(
        "--tolerance-deg",
        type=float,
        default=DEFAULT_TOLERANCE_DEG,
        help="a symmetry's views must differ less than poses this far apart do (default %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="cameras, lights and turns follow it")
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    path = write_models_info(args.data, args.views, args.tolerance_deg, args.seed, progress=not args.no_progress)
    info = json.loads(path.read_text())
    found = {n: e for n, e in info.items() if symmetry.is_symmetric(e)}
    for name, entry in found.items():
        print(f"{name}: {len(entry['symmetries_discrete'])} discrete, {len(entry['symmetries_continuous'])} continuous")
    print(f"{len(found)} of {len(info)} objects symmetric -> {path}")
    return 0
