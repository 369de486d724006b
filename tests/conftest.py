"""Shared fixtures: tiny datasets in the data_gen format (version 1), written directly with numpy/cv2.

Each synthetic object is a handful of coloured 3D blobs; a view is their orthographic projection
under the view's rotation, painted far to near, so the image depends on the whole rotation.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

REAL_WEIGHTS = Path(
    os.environ.get("EFFGROT_WEIGHTS_DIR") or Path(__file__).resolve().parents[1] / ".." / "shared" / "weights"
)


@pytest.fixture
def real_taef2(monkeypatch) -> Path:
    """The folder of the real TAEF2 weights, named by ``$EFFGROT_WEIGHTS_DIR`` for the test (the
    shipped models need them); the test is skipped where they are absent."""
    if not (REAL_WEIGHTS / "taef2_encoder.pth").is_file():
        pytest.skip(f"real TAEF2 weights absent: no {REAL_WEIGHTS / 'taef2_encoder.pth'}")
    monkeypatch.setenv("EFFGROT_WEIGHTS_DIR", str(REAL_WEIGHTS))
    return REAL_WEIGHTS


def _random_rotations_np(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform rotations (n, 3, 3) float64 from random unit quaternions."""
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def render_blobs(points: np.ndarray, colours: np.ndarray, radii: np.ndarray, R: np.ndarray, size: int) -> np.ndarray:
    """RGBA uint8 (size, size, 4) of blobs at ``points`` (P, 3) seen under rotation ``R`` (3, 3)."""
    cam = points @ R.T
    image = np.zeros((size, size, 4), np.uint8)
    scale, centre, shift = size * 0.3, size / 2.0, 4
    for p in np.argsort(-cam[:, 2]):  # far (large z) first
        u, v = centre + scale * cam[p, 0], centre + scale * cam[p, 1]
        radius = radii[p] * size * (1.0 - 0.15 * cam[p, 2])
        colour = tuple(int(c) for c in colours[p]) + (255,)
        cv2.circle(
            image, (int(u * 2**shift), int(v * 2**shift)), int(radius * 2**shift), colour, -1, cv2.LINE_AA, shift
        )
    return image


def write_renders(
    root: Path, splits: dict[str, int], num_views: int, size: int = 32, seed: int = 0, format_version: int = 1
) -> Path:
    """Writes a data_gen format dataset: ``splits`` maps split name -> number of objects."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    objects = []
    for split, count in splits.items():
        for i in range(count):
            name = f"{split}_{i:03d}"
            num_blobs = 6
            points = rng.uniform(-1.0, 1.0, (num_blobs, 3))
            colours = rng.integers(40, 256, (num_blobs, 3))
            radii = rng.uniform(0.05, 0.12, num_blobs)
            R = _random_rotations_np(rng, num_views)
            views = root / "objects" / name / "views"
            views.mkdir(parents=True)
            for v in range(num_views):
                rgba = render_blobs(points, colours, radii, R[v], size)
                cv2.imwrite(str(views / f"{v:04d}.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
            intrinsics = np.tile(np.array([[100.0, 0, size / 2], [0, 100.0, size / 2], [0, 0, 1]]), (num_views, 1, 1))
            np.savez(
                root / "objects" / name / "cameras.npz",
                R=R,
                t=np.tile([0.0, 0.0, 3.0], (num_views, 1)),
                K=intrinsics,
                crop_box=np.tile([0, 0, size, size], (num_views, 1)),
                render_size=np.int64(size),
            )
            objects.append({"name": name, "source": f"synthetic:{name}", "split": split, "num_views": num_views})
    manifest = {
        "format": "effgrot-renders",
        "format_version": format_version,
        "settings": {"size": size, "num_views": num_views},
        "seed": seed,
        "versions": {"generator": "tests/conftest.py"},
        "objects": objects,
        "failed": [],
        "complete": True,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return root


def all_files(root: Path) -> dict[str, bytes]:
    """Every file under ``root``: relative path -> bytes (to compare two output trees byte for byte)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def make_stub_encoder(fingerprint: str = "stub-1", channels: int = 4):
    """A fast stand-in encoder: 8x8 average pooling then a fixed channel projection,
    (B, H, W, 3) -> (B, H/8, W/8, C)."""
    import jax.numpy as jnp

    from effgrot_jax.encoders import Encoder

    projection = jnp.asarray(np.random.default_rng(len(fingerprint)).normal(size=(3, channels)), jnp.float32)

    def apply(params, images):
        b, h, w, _ = images.shape
        return images.reshape(b, h // 8, 8, w // 8, 8, 3).mean(axis=(2, 4)) @ params

    return Encoder("stub", projection, apply, channels, fingerprint)


@pytest.fixture
def stub_encoder():
    """Factory: ``stub_encoder(fingerprint='stub-1', channels=4) -> Encoder``."""
    return make_stub_encoder


@pytest.fixture(scope="session")
def tiny_renders(tmp_path_factory) -> Path:
    """10 training + 3 validation objects x 24 views at 32x32 (shared: its latent cache is reused)."""
    return write_renders(tmp_path_factory.mktemp("renders") / "tiny", {"train": 10, "val": 3}, num_views=24)


@pytest.fixture
def make_renders(tmp_path):
    """Factory for a private dataset: ``make_renders(splits={'train': 4}, num_views=12, ...)``."""
    counter = iter(range(1000))

    def make(**kwargs) -> Path:
        return write_renders(tmp_path / f"renders{next(counter)}", **kwargs)

    return make
