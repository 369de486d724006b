"""Latents of every stored view, computed once with the frozen encoder and cached beside the dataset.

Layout: ``DATA/latents/<encoder fingerprint>-<crop>-<backgrounds>/``
    cache.json          what made the cache (encoder name and fingerprint, crop, backgrounds)
    <object>.npz        latents (V, variants, h, w, C) float16, rotations (V, 3, 3) float32,
                        source_digest (sha1 of the object's cameras.npz, to notice a re-render)

Every file is written to a temporary name and renamed, so a run killed mid-way leaves only whole
files and the next run resumes with the objects still missing. With backgrounds, each view gets
``variants`` composites, each on a different background drawn deterministically from the object name.
With ``grey_object_prob``, that share of the objects (drawn from the name too, so an object's query
and reference caches agree) is turned a shaded grey in every view and variant before compositing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from effgrot_jax import augment, encoders
from effgrot_jax import backgrounds as bg
from effgrot_jax.files import write_atomic

CACHE_FORMAT_VERSION = 1
_BACKGROUND_SEED = 20260101  # fixed, so a cache does not depend on the training seed
_GREY_SEED = 20261220

BackgroundSource = augment.BackgroundSource


class CachedLatents(NamedTuple):
    """Latents of some objects, in RAM: lists with one entry per object.

    latents[o]: (V_o, variants, h, w, C) float16; rotations[o]: (V_o, 3, 3) float32.
    """

    names: list[str]
    latents: list[np.ndarray]
    rotations: list[np.ndarray]


def background_source(backgrounds: str, mix: augment.BackgroundMix | None = None) -> BackgroundSource | None:
    """``'none'`` -> None; ``'builtin'`` -> procedural backgrounds; ``'mix'`` -> ``mix`` (black, plain,
    procedural and photo backgrounds at random); a folder -> random crops of its images."""
    if backgrounds == "none":
        return None
    if backgrounds == "builtin":
        return bg.builtin_backgrounds
    if backgrounds == "mix":
        return (mix or augment.BackgroundMix()).source()
    folder = Path(backgrounds)
    if not folder.is_dir():
        raise ValueError(
            f"`config.data.backgrounds` must be 'none', 'builtin', 'mix' or a folder of images, got {backgrounds!r}"
        )
    pool = bg.load_backgrounds(folder)
    return lambda rng, n, size: bg.random_crops(rng, pool, n, size)


def _folder_hash(folder) -> str:
    folder = Path(folder)
    listing = sorted((p.name, p.stat().st_size) for p in folder.iterdir()) if folder.is_dir() else []
    return hashlib.sha1(json.dumps(listing).encode()).hexdigest()[:10]


def _manifest_hash(folder) -> str:
    manifest = Path(folder).expanduser() / "manifest.json"
    return hashlib.sha1(manifest.read_bytes()).hexdigest()[:10] if manifest.is_file() else "missing"


_FIRST_MIX_FIELDS = ("black", "plain", "builtin", "photo", "photos")


def background_key(
    backgrounds: str,
    variants: int,
    corruption: augment.Corruption = augment.NONE,
    mix: augment.BackgroundMix | None = None,
    grey_object_prob: float = 0.0,
) -> str:
    """Short name of a view setting for the cache folder: ``none``, ``builtin4``, ``dir<hash>4``,
    ``mix<hash>4``; with a corruption, ``-c<hash>`` of its fields is appended, with grey objects
    ``-g<prob>``."""
    if variants < 1:
        raise ValueError(f"`config.data.background_variants` must be >= 1, got {variants}")
    if not 0 <= grey_object_prob <= 1:
        raise ValueError(f"`config.data.grey_object_prob` must be in [0, 1], got {grey_object_prob}")
    if backgrounds == "none":
        key = "none" if variants == 1 else f"none{variants}"
    elif backgrounds == "builtin":
        key = f"builtin{variants}"
    elif backgrounds == "mix":
        mix = mix or augment.BackgroundMix()
        # Fields added after the first caches enter the key only when set, so those caches keep their names.
        fields = {
            f.name: getattr(mix, f.name)
            for f in dataclasses.fields(mix)
            if f.name in _FIRST_MIX_FIELDS or getattr(mix, f.name) != f.default
        }
        fields["photos"] = _folder_hash(mix.photo_folder()) if mix.photo > 0 else None
        if mix.clutter > 0:
            fields["clutter_views"] = _manifest_hash(mix.clutter_views)
        key = f"mix{hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:10]}{variants}"
    else:
        key = f"dir{_folder_hash(backgrounds)}{variants}"
    if corruption != augment.NONE:
        fields = json.dumps(dataclasses.asdict(corruption), sort_keys=True)
        key += f"-c{hashlib.sha1(fields.encode()).hexdigest()[:8]}"
    if grey_object_prob > 0:
        key += f"-g{grey_object_prob:g}"
    return key


def cache_dir(data_path, fingerprint: str, crop_size: int, view_key: str) -> Path:
    """``view_key``: :func:`background_key` of the view setting."""
    safe_fingerprint = re.sub(r"[^A-Za-z0-9._-]+", "_", fingerprint)
    return Path(data_path) / "latents" / f"{safe_fingerprint}-{crop_size}-{view_key}"


def prepare_views(
    images: np.ndarray,
    masks: np.ndarray | None,
    crop_size: int,
    source: BackgroundSource | None,
    variants: int,
    rng: np.random.Generator,
    corruption: augment.Corruption = augment.NONE,
) -> np.ndarray:
    """Composites, corrupts and resizes views: uint8 (V, S, S, 3), masks (V, S, S) -> float32 (V, variants, c, c, 3) in [0, 1].

    Without a background source and corruption the views are used as stored (``variants`` must then be 1).
    With a corruption, every variant is :func:`augment.corrupt_views` of the views (fresh draws each).
    """
    num_views, size = images.shape[0], images.shape[1]
    if corruption != augment.NONE:
        composites = np.stack(
            [augment.corrupt_views(images, masks, rng, corruption, source) for _ in range(variants)], axis=1
        )
    elif source is None:
        composites = images[:, None]
    else:
        if masks is None:
            raise ValueError("background augmentation needs object masks, but the dataset has none")
        backgrounds = source(rng, num_views * variants, size).reshape(num_views, variants, size, size, 3)
        composites = np.stack([bg.composite(images, masks, backgrounds[:, j]) for j in range(variants)], axis=1)
    if size != crop_size:
        flat = encoders.resize_square(composites.reshape((-1, size, size, 3)), crop_size)
        composites = flat.reshape(composites.shape[:2] + (crop_size, crop_size, 3))
    return composites.astype(np.float32) / 255.0


def object_colours(images: np.ndarray, name: str, grey_object_prob: float) -> np.ndarray:
    """The views uint8 (V, S, S, 3) of object ``name`` as cached: at chance ``grey_object_prob``,
    drawn from the name alone, all of them one shaded grey (channel mean times 0.8-1.6), as
    untextured real meshes render; otherwise as rendered."""
    if grey_object_prob == 0:
        return images
    rng = np.random.default_rng([_GREY_SEED, zlib.crc32(name.encode())])
    return augment.to_grey(images, rng.uniform(0.8, 1.6)) if rng.random() < grey_object_prob else images


def _source_digest(data_path: Path, name: str) -> str:
    return hashlib.sha1((data_path / "objects" / name / "cameras.npz").read_bytes()).hexdigest()


def _savez(path: Path, arrays: dict) -> None:
    with path.open("wb") as f:  # a file object: np.savez would append ".npz" to the temporary name
        np.savez(f, **arrays)


def _is_current(file: Path, digest: str) -> bool:
    if not file.exists():
        return False
    try:
        with np.load(file) as stored:
            return str(stored["source_digest"]) == digest
    except (OSError, ValueError, KeyError):  # truncated by a crash outside our atomic rename: rebuild
        return False


def _check_or_write_info(directory: Path, info: dict) -> None:
    info_file = directory / "cache.json"
    if info_file.exists():
        stored = json.loads(info_file.read_text())
        if stored.get("encoder_fingerprint") != info["encoder_fingerprint"]:
            raise ValueError(
                f"latent cache {directory} was computed with encoder {stored.get('encoder_name')!r} "
                f"(fingerprint {stored.get('encoder_fingerprint')!r}), not with the configured encoder "
                f"{info['encoder_name']!r} (fingerprint {info['encoder_fingerprint']!r}); delete the folder to rebuild it"
            )
        if stored != info:
            raise ValueError(f"latent cache {directory} was made with other settings: {stored} != {info}; delete it")
        return
    directory.mkdir(parents=True, exist_ok=True)
    write_atomic(info_file, lambda p: p.write_text(json.dumps(info, indent=1)))


def build(
    dataset,
    data_path,
    encoder,
    names: Sequence[str],
    *,
    crop_size: int,
    backgrounds: str = "none",
    variants: int = 1,
    batch_size: int = 64,
    progress: bool = True,
    corruption: augment.Corruption = augment.NONE,
    mix: augment.BackgroundMix | None = None,
    grey_object_prob: float = 0.0,
) -> Path:
    """Encodes the views of ``names`` that are not cached yet (or whose renders changed); returns the folder.

    ``dataset``: an opened renders dataset (``.load(name) -> ObjectViews``). Raises ValueError if the
    folder holds latents of another encoder.
    """
    data_path = Path(data_path)
    variants = 1 if backgrounds == "none" and corruption == augment.NONE else variants
    view_key = background_key(backgrounds, variants, corruption, mix, grey_object_prob)
    directory = cache_dir(data_path, encoder.fingerprint, crop_size, view_key)
    _check_or_write_info(
        directory,
        {
            "cache_format_version": CACHE_FORMAT_VERSION,
            "encoder_name": encoder.name,
            "encoder_fingerprint": encoder.fingerprint,
            "crop_size": crop_size,
            "backgrounds": view_key,
            "variants": variants,
        },
    )
    digests = {name: _source_digest(data_path, name) for name in names}
    todo = [name for name in names if not _is_current(directory / f"{name}.npz", digests[name])]
    if not todo:
        return directory
    source = background_source(backgrounds, mix)
    encode = encoders.make_batched_encode(encoder, batch_size)
    for name in tqdm(todo, desc=f"encoding views ({encoder.name})", unit="object", disable=not progress):
        views = dataset.load(name)
        rng = np.random.default_rng([_BACKGROUND_SEED, zlib.crc32(name.encode())])
        coloured = object_colours(views.images, name, grey_object_prob)
        images = prepare_views(coloured, views.masks, crop_size, source, variants, rng, corruption)
        latents = encode(images.reshape((-1,) + images.shape[2:]))
        latents = latents.reshape(images.shape[:2] + latents.shape[1:]).astype(np.float16)
        arrays = dict(
            latents=latents, rotations=np.asarray(views.rotations, np.float32), source_digest=np.asarray(digests[name])
        )
        write_atomic(directory / f"{name}.npz", lambda p, arrays=arrays: _savez(p, arrays))
    return directory


def load(directory, names: Sequence[str]) -> CachedLatents:
    """Reads the cached latents of ``names`` into RAM."""
    directory = Path(directory)
    latents, rots = [], []
    for name in names:
        file = directory / f"{name}.npz"
        if not file.exists():
            raise ValueError(f"latent cache {directory} has no entry for object {name!r}; build it first")
        with np.load(file) as stored:
            latents.append(stored["latents"])
            rots.append(stored["rotations"])
    return CachedLatents(list(names), latents, rots)


def latent_stats(latents: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """Per-channel mean and std (C,) float32 over every view and variant of ``latents`` (..., C)."""
    channels = latents[0].shape[-1]
    total, total_sq, count = np.zeros(channels), np.zeros(channels), 0
    for x in latents:
        flat = x.reshape(-1, channels).astype(np.float64)
        total += flat.sum(0)
        total_sq += np.square(flat).sum(0)
        count += flat.shape[0]
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean**2, 0.0))
    return {"mean": mean.astype(np.float32), "std": np.maximum(std, 1e-6).astype(np.float32)}
