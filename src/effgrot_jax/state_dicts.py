"""Weights I/O shared by the encoders and the DINOv2 import: state dicts of `torch.save` zip files
(read without torch) or safetensors files, as numpy arrays.

The file is a zip archive `<prefix>/data.pkl` + `<prefix>/data/<key>` (one raw storage each).
The pickle is read with a restricted unpickler: only the few globals a plain state dict
needs resolve, each to a local stand-in, so loading runs no code from the file.
"""

from __future__ import annotations

import collections
import pickle
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np
from safetensors import safe_open

_STORAGE_DTYPES = {
    "HalfStorage": np.dtype(np.float16),
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
}


class _StorageType:
    """Stand-in for a `torch.XStorage` class: only its dtype matters."""

    def __init__(self, dtype: np.dtype):
        self.dtype = dtype


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    """Views `storage` (1-D array) with torch's element offset/strides; returns a contiguous copy."""
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or storage_offset < 0 or any(s < 0 for s in size + stride):
        raise ValueError(f"bad tensor layout: size {size}, stride {stride}, offset {storage_offset}")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
        raise ValueError(
            f"tensor (size {size}, stride {stride}, offset {storage_offset}) "
            f"reads past its storage of {storage.size} elements"
        )
    view = np.lib.stride_tricks.as_strided(
        storage[storage_offset:], shape=size, strides=tuple(s * storage.itemsize for s in stride), writeable=False
    )
    return np.array(view)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    **{("torch", name): _StorageType(dtype) for name, dtype in _STORAGE_DTYPES.items()},
}


class _StateDictUnpickler(pickle.Unpickler):
    def __init__(self, file, archive: zipfile.ZipFile, prefix: str, byteorder: str):
        super().__init__(file)
        self._archive, self._prefix, self._byteorder = archive, prefix, byteorder
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module, name):
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"refusing to load global {module}.{name}: not part of a plain tensor state dict"
            ) from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        if key not in self._storages:
            raw = self._archive.read(f"{self._prefix}/data/{key}")
            dtype = storage_type.dtype.newbyteorder("<" if self._byteorder == "little" else ">")
            if len(raw) < numel * dtype.itemsize:
                raise ValueError(f"storage {key} holds {len(raw)} bytes, expected {numel} x {dtype.itemsize}")
            self._storages[key] = np.frombuffer(raw, dtype, count=numel).astype(storage_type.dtype)
        return self._storages[key]


def load_torch_state_dict(path) -> dict[str, np.ndarray]:
    """Loads a zip-format `torch.save` state dict as `{key: np.ndarray}` (dtypes kept; bfloat16 via ml_dtypes)."""
    path = Path(path)
    if not zipfile.is_zipfile(path):
        raise ValueError(f"`path` {path} is not a zip-format torch.save file (legacy or corrupt)")
    with zipfile.ZipFile(path) as archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise ValueError(f"`path` {path}: expected one <prefix>/data.pkl in the archive, found {pickles}")
        prefix = pickles[0].split("/")[0]
        names = set(archive.namelist())
        byteorder = archive.read(f"{prefix}/byteorder").decode() if f"{prefix}/byteorder" in names else "little"
        with archive.open(pickles[0]) as file:
            state = _StateDictUnpickler(file, archive, prefix, byteorder).load()
    if not isinstance(state, dict) or not all(isinstance(v, np.ndarray) for v in state.values()):
        raise ValueError(f"`path` {path} does not hold a flat state dict of tensors")
    return dict(state)


def load_state_dict(path) -> dict[str, np.ndarray]:
    """A `torch.save` zip file or a safetensors file -> `{key: np.ndarray}` (numpy dtypes; bfloat16 via ml_dtypes)."""
    path = Path(path)
    if zipfile.is_zipfile(path):
        return load_torch_state_dict(path)
    try:
        with safe_open(str(path), framework="flax") as file:
            return {key: np.asarray(file.get_tensor(key)) for key in file.keys()}
    except Exception as error:  # safetensors raises its own error types
        raise ValueError(f"`path` {path} is neither a torch.save zip nor a safetensors file: {error}") from error
