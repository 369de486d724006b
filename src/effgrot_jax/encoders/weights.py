"""Finding encoder weight files: explicit path, `$EFFGROT_WEIGHTS_DIR`, user cache, download."""

from __future__ import annotations

import hashlib
import os
import tempfile
import urllib.request
from pathlib import Path

_TAESD_URL = "https://github.com/madebyollin/taesd/raw/main/{}"
_SDVAE_URL = (
    "https://huggingface.co/stable-diffusion-v1-5/stable-diffusion-v1-5/resolve/main/"
    "vae/diffusion_pytorch_model.safetensors"
)
# name -> (local file name, download URL)
WEIGHT_FILES = {
    **{
        name: (f"{name}_encoder.pth", _TAESD_URL.format(f"{name}_encoder.pth"))
        for name in ("taesd", "taesdxl", "taesd3", "taef1", "taef2")
    },
    "sdvae": ("sdvae_sd15.safetensors", _SDVAE_URL),
}
WEIGHTS_DIR_ENV = "EFFGROT_WEIGHTS_DIR"


class WeightsNotFoundError(FileNotFoundError):
    """The weight file is nowhere local and could not be downloaded."""


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "effgrot_jax"


def _check_name(name: str) -> None:
    if name not in WEIGHT_FILES:
        raise ValueError(f"`name` must be one of {sorted(WEIGHT_FILES)}, got {name!r}")


def download(url: str, dest: Path) -> None:
    """Downloads `url` to `dest` atomically (temp file in the same folder, then rename)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=dest.name + ".", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(url, timeout=60) as response:
            while chunk := response.read(1 << 20):
                out.write(chunk)
        os.replace(tmp, dest)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def resolve_weights(name: str, path=None, download_missing: bool = True) -> Path:
    """Path of the weight file for encoder `name`.

    Order: explicit `path` (must exist); `$EFFGROT_WEIGHTS_DIR/<file>`; `<user cache>/<file>`;
    else (if `download_missing`) download into the user cache. Raises WeightsNotFoundError when all fail.
    """
    _check_name(name)
    file_name, url = WEIGHT_FILES[name]
    if path is not None:
        path = Path(path).expanduser()
        if not path.is_file():
            raise WeightsNotFoundError(f"weights for {name!r}: `path` {path} does not exist or is not a file")
        return path
    env_dir = os.environ.get(WEIGHTS_DIR_ENV)
    candidates = ([Path(env_dir).expanduser() / file_name] if env_dir else []) + [cache_dir() / file_name]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    dest = cache_dir() / file_name
    looked = ", ".join(str(c) for c in candidates)
    advice = (
        f"Download {url} yourself and put it at {dest}, or in a folder named by ${WEIGHTS_DIR_ENV}, "
        "or pass its path explicitly."
    )
    if not download_missing:
        raise WeightsNotFoundError(
            f"weights for encoder {name!r} ({file_name}) not found (looked in: {looked}). {advice}"
        )
    try:
        download(url, dest)
    except OSError as error:  # urllib's URLError/HTTPError are OSErrors
        raise WeightsNotFoundError(
            f"weights for encoder {name!r} ({file_name}) not found (looked in: {looked}) "
            f"and the download failed ({error}). {advice}"
        ) from error
    return dest


def sha256_of(path, chunk_size: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while chunk := file.read(chunk_size):
            digest.update(chunk)
    return digest.hexdigest()
