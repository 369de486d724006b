"""Finding and loading mesh files (one object = one mesh file with its materials and textures)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import trimesh

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl")
# Known dataset layouts: (glob under the root, how many folders above the file name the object).
_LAYOUTS = (
    ("**/models/model_normalized.obj", 2),  # ShapeNet v2: <synset>/<id>/models/model_normalized.obj
    ("**/meshes/model.obj", 2),  # Google Scanned Objects: <name>/meshes/model.obj
)


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "mesh"


def find_meshes(root: str | Path) -> list[tuple[str, Path]]:
    """(object name, mesh path) for every object under ``root``, sorted by path.

    ShapeNet and GSO folders count as one object each (named after the model folder, with the
    ShapeNet synset in front); other mesh files found recursively count one object per file,
    named after their path relative to ``root``. Names are unique.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--meshes: {root} is not a folder")
    found: dict[Path, str] = {}
    object_roots: list[Path] = []
    for pattern, levels in _LAYOUTS:
        for path in sorted(root.glob(pattern)):
            object_root = path.parents[levels - 1]
            object_roots.append(object_root)
            found[path] = str(object_root.relative_to(root))
    for path in sorted(root.rglob("*")):
        if path.suffix.lower() not in MESH_SUFFIXES or not path.is_file() or path in found:
            continue
        if any(r in path.parents for r in object_roots):
            continue  # another file of a ShapeNet/GSO object
        found[path] = str(path.relative_to(root).with_suffix(""))
    names: dict[str, int] = {}
    result = []
    for path in sorted(found):
        name = _safe_name(found[path])
        names[name] = names.get(name, 0) + 1
        result.append((name if names[name] == 1 else f"{name}_{names[name]}", path))
    if not result:
        raise ValueError(f"--meshes: no mesh files ({', '.join(MESH_SUFFIXES)}) under {root}")
    return result


def load_mesh(path: str | Path) -> tuple[list[trimesh.Trimesh], np.ndarray, float]:
    """Loads a mesh file, centred and scaled to the unit sphere.

    Returns ``(meshes, centre (3,), radius)``: the geometries with their own materials, in the
    normalised frame ``x_norm = (x_file - centre) / radius`` (centre: middle of the bounding box;
    radius: distance of the farthest vertex). Raises ValueError for an empty or degenerate mesh.
    """
    loaded = trimesh.load(str(path), force="scene", process=False)
    meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not meshes:
        raise ValueError(f"{path}: no triangles")
    points = np.concatenate([m.vertices for m in meshes])
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{path}: non-finite vertex coordinates")
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    radius = float(np.linalg.norm(points - centre, axis=-1).max())
    if radius < 1e-9 or sum(m.area for m in meshes) < 1e-10 * radius**2:
        raise ValueError(f"{path}: degenerate mesh (zero size or area)")
    for m in meshes:
        m.apply_translation(-centre)
        m.apply_scale(1.0 / radius)
    return meshes, centre, radius
