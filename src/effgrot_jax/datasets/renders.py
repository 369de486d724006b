"""Reader of the data_gen output format, version 1 (see data_gen/README.md).

ds = open_renders("data/train")
for name in ds.object_names("train"):
    views = ds.load(name)      # ObjectViews: images (V,S,S,3) uint8, rotations (V,3,3), masks (V,S,S)

An optional ``models_info.json`` beside the manifest (BOP's layout keyed by object name, as
``python -m data_gen symmetries`` writes it) gives the objects' symmetries (``ObjectViews.symmetries``).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from effgrot_jax import symmetry
from effgrot_jax.datasets.types import ObjectViews
from effgrot_jax.rotations import check_rotations

FORMAT = "effgrot-renders"
FORMAT_VERSION = 1
MODELS_INFO = "models_info.json"
SPLITS = ("train", "val", "test")


class RenderedDataset:
    """A rendered dataset folder: ``.root``, ``.manifest``, ``.object_names(split)``, ``.load(name)``."""

    def __init__(self, root: Path, manifest: dict):
        self.root = root
        self.manifest = manifest
        self._objects = {o["name"]: o for o in manifest["objects"]}
        info_path = root / MODELS_INFO
        try:
            self.models_info = json.loads(info_path.read_text()) if info_path.is_file() else {}
        except json.JSONDecodeError as error:
            raise ValueError(f"{info_path} is not valid JSON: {error}") from None

    @property
    def complete(self) -> bool:
        """False while the render that writes this folder is still running (or was interrupted)."""
        return bool(self.manifest.get("complete", False))

    def __len__(self) -> int:
        return len(self._objects)

    def object_names(self, split: str | None = None) -> list[str]:
        """Names of the objects (of one split: 'train', 'val' or 'test'), in manifest order."""
        if split is None:
            return list(self._objects)
        if split not in SPLITS:
            raise ValueError(f"`split` must be one of {SPLITS} or None, got {split!r}")
        return [n for n, o in self._objects.items() if o["split"] == split]

    def _object_dir(self, name: str) -> Path:
        if name not in self._objects:
            raise ValueError(f"object {name!r} is not in {self.root}/manifest.json")
        return self.root / "objects" / name

    def cameras(self, name: str) -> dict[str, np.ndarray]:
        """The object's ``cameras.npz``: R (V,3,3), t (V,3), K (V,3,3), crop_box (V,4), render_size, ..."""
        with np.load(self._object_dir(name) / "cameras.npz") as data:
            return {k: data[k] for k in data.files}

    def load(self, name: str, composited: bool = False) -> ObjectViews:
        """All views of one object; ``composited`` takes the ``views_bg/`` copies (rendered with
        backgrounds) instead of the views on black."""
        folder = self._object_dir(name)
        views_dir = folder / ("views_bg" if composited else "views")
        num_views = self._objects[name]["num_views"]
        paths = [views_dir / f"{v:04d}.png" for v in range(num_views)]
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise ValueError(f"object {name!r}: {len(missing)} of {num_views} views missing, e.g. {missing[0]}")
        rgba = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]
        if not composited:
            images = np.stack([cv2.cvtColor(x, cv2.COLOR_BGRA2RGB) for x in rgba])
            masks = np.stack([x[..., 3] >= 128 for x in rgba])
        else:
            images = np.stack([cv2.cvtColor(x, cv2.COLOR_BGR2RGB) for x in rgba])
            plain = [cv2.imread(str(folder / "views" / p.name), cv2.IMREAD_UNCHANGED) for p in paths]
            masks = np.stack([x[..., 3] >= 128 for x in plain])
        rotations = check_rotations(self.cameras(name)["R"], f"{name}/cameras.npz R")
        if len(rotations) != num_views:
            raise ValueError(f"object {name!r}: {len(rotations)} rotations for {num_views} views")
        symmetries = symmetry.group_or_none(self.models_info.get(name, {}), name=name)
        return ObjectViews(name=name, images=images, rotations=rotations, masks=masks, symmetries=symmetries)


def open_renders(path: str | Path) -> RenderedDataset:
    """Opens a data_gen output folder; ValueError if it is missing, has no (valid) manifest, is
    another format or version, or lists no objects."""
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"renders folder {root} does not exist")
    manifest_path = root / "manifest.json"
    if not manifest_path.is_file():
        raise ValueError(f"{root} has no manifest.json: not a data_gen output folder (or the render never started)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{manifest_path} is not valid JSON: {error}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{manifest_path}: format {got!r} is not {FORMAT!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{manifest_path}: format_version {manifest.get('format_version')!r} is not supported "
            f"(this reader reads version {FORMAT_VERSION})"
        )
    if not manifest.get("objects"):
        raise ValueError(f"{manifest_path} lists no objects ({len(manifest.get('failed', []))} failed)")
    return RenderedDataset(root, manifest)
