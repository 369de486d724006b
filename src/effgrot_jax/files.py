"""Atomic file writes (bytes, text, safetensors): a reader (or a run killed mid-write) sees the old file or the new one, never a part."""

from __future__ import annotations

import glob
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from safetensors.numpy import save


def _umask() -> int:
    mask = os.umask(0)  # reading the umask means setting it: put it straight back
    os.umask(mask)
    return mask


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


def remove_stale_temporaries(path) -> None:
    """Deletes the temporary files that runs killed while writing ``path`` atomically left beside it.

    Call it only where no other process is writing ``path`` (e.g. when a job resumes its own folder).
    """
    path = Path(path)
    for stale in path.parent.glob(f"{glob.escape(_temporary_prefix(path))}*.tmp"):
        stale.unlink(missing_ok=True)


def write_atomic(path, write: Callable[[Path], None]) -> Path:
    """Calls ``write(tmp)`` on a temporary path beside ``path``, then renames it to ``path``.

    The file gets the permissions a plain ``open(path, "w")`` would give (mkstemp's are owner-only).
    The temporary file is removed if ``write`` raises. Returns ``path``.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temporary_prefix(path), suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomic(path, data: bytes) -> Path:
    return write_atomic(path, lambda tmp: tmp.write_bytes(data))


def write_text_atomic(path, text: str) -> Path:
    return write_atomic(path, lambda tmp: tmp.write_text(text))


def write_safetensors_atomic(path, arrays: dict) -> Path:
    """``arrays`` (name -> array-like) as one safetensors file, written atomically."""
    # np.require keeps 0-d arrays (scalar parameters) 0-d; np.ascontiguousarray would make them (1,).
    return write_bytes_atomic(path, save({k: np.require(np.asarray(v), requirements="C") for k, v in arrays.items()}))
