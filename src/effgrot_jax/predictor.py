"""Images and rotations in, rotations out: a trained Eff-GRot net bundled with its encoder.

    predictor = Predictor(net, variables, encoder, crop_size=64)
    predictor.onboard(ref_images, ref_rotations)     # (K, H, W, 3) uint8 or float in [0, 1], (K, 3, 3)
    R = predictor.predict(query_images)              # (Q, 3, 3) numpy
    predictor.save(dir); predictor = Predictor.load(dir, encoder)

Images are object-centred crops of any size; they are resized to ``crop_size`` x ``crop_size``
with ``cv2.INTER_AREA``. Saved folders hold ``variables.safetensors``, ``references.safetensors``
(once onboarded) and ``predictor.json`` (net fields, crop size, encoder fingerprint), each written
atomically; ``predictor.json`` is written last.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from safetensors.numpy import load_file, save

from effgrot_jax import model, rotations, validation

FORMAT = "effgrot-predictor"
FORMAT_VERSION = 1
BATCH_SIZE = 64  # images encoded per call: bounds the encoder's activation memory


class Predictor:
    def __init__(self, net: model.EffGRot, variables: dict, encoder, crop_size: int = 64,
                 references: model.References | None = None):
        if crop_size <= 0 or crop_size % 8:
            raise ValueError(f"`crop_size` must be a positive multiple of 8, got {crop_size}")
        channels = variables["latent_stats"]["mean"].shape[0]
        in_features = variables["params"]["latent_proj"]["kernel"].shape[0]
        if encoder.latent_channels != channels or (crop_size // 8) ** 2 * channels != in_features:
            raise ValueError(
                f"`encoder` {encoder.name!r} gives {encoder.latent_channels}-channel latents of "
                f"{crop_size // 8}x{crop_size // 8} at crop_size {crop_size}, but the net was built for "
                f"{channels} channels and h*w*C = {in_features}"
            )
        self.net, self.variables, self.encoder, self.crop_size = net, variables, encoder, crop_size
        self.references = references
        self._encode = jax.jit(encoder.apply)
        self._onboard = jax.jit(functools.partial(model.onboard, net))
        self._predict = jax.jit(self._predict_from_images, static_argnames="return_attention")

    def _predict_from_images(self, encoder_params, variables, references, images, return_attention):
        latents = self.encoder.apply(encoder_params, images)
        return model.predict(self.net, variables, references, latents, return_attention=return_attention)

    def _prepare(self, images, name: str) -> np.ndarray:
        """Validated float32 (B, crop, crop, 3) in [0, 1]."""
        images = validation.check_images(images, name)
        size = (self.crop_size, self.crop_size)
        if images.shape[1:3] == size:
            return images
        return np.stack([cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in images])

    def onboard(self, images, ref_rotations) -> "Predictor":
        """Encodes and stores the references: images (K, H, W, 3), rotations (K, 3, 3). Returns self."""
        images = self._prepare(images, "images")
        ref_rotations = rotations.check_rotations(ref_rotations, "rotations")
        if ref_rotations.ndim != 3:
            raise ValueError(f"`rotations` must have shape (K, 3, 3), got {ref_rotations.shape}")
        validation.check_same_count(images, ref_rotations, "images", "rotations")
        latents = jnp.concatenate(
            [self._encode(self.encoder.params, images[i:i + BATCH_SIZE]) for i in range(0, len(images), BATCH_SIZE)]
        )
        self.references = self._onboard(self.variables, latents, ref_rotations)
        return self

    def predict(self, images, return_attention: bool = False):
        """Rotations (Q, 3, 3) float32 numpy of query images (Q, H, W, 3); with ``return_attention``
        also the last layer's attention over the references (Q, K), rows summing to 1."""
        if self.references is None:
            raise ValueError("Predictor.predict: no references; call `onboard(images, rotations)` first")
        images = self._prepare(images, "images")
        outputs = [
            self._predict(self.encoder.params, self.variables, self.references, images[i:i + BATCH_SIZE],
                          return_attention=return_attention)
            for i in range(0, len(images), BATCH_SIZE)
        ]
        if not return_attention:
            return np.concatenate([np.asarray(R) for R in outputs])
        return tuple(np.concatenate([np.asarray(o[j]) for o in outputs]) for j in range(2))

    def save(self, directory) -> Path:
        """Writes the predictor (and its references, once onboarded) to ``directory``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        _atomic_safetensors(directory / "variables.safetensors", traverse_util.flatten_dict(self.variables, sep="/"))
        if self.references is not None:
            arrays = {"tokens": self.references.tokens, "keys": self.references.keys, "values": self.references.values}
            _atomic_safetensors(directory / "references.safetensors", {k: v for k, v in arrays.items() if v is not None})
        meta = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "net": model.net_fields(self.net),
            "crop_size": self.crop_size, "encoder": {"name": self.encoder.name, "fingerprint": self.encoder.fingerprint},
            "num_references": None if self.references is None else int(self.references.tokens.shape[0]),
        }
        _atomic_write(directory / "predictor.json", json.dumps(meta, indent=2).encode())
        return directory

    @classmethod
    def load(cls, directory, encoder) -> "Predictor":
        """Reads a folder written by :meth:`save`; ``encoder`` must have the saved fingerprint."""
        directory = Path(directory)
        meta_path = directory / "predictor.json"
        if not meta_path.is_file():
            raise ValueError(f"Predictor.load: `directory` {str(directory)!r} has no predictor.json")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"Predictor.load: {meta_path} is not {FORMAT} version {FORMAT_VERSION}")
        if encoder.fingerprint != meta["encoder"]["fingerprint"]:
            raise ValueError(
                f"Predictor.load: `encoder` has fingerprint {encoder.fingerprint!r}, but the net was trained "
                f"and the references encoded with {meta['encoder']['fingerprint']!r}"
            )
        as_jax = lambda arrays: {k: jnp.asarray(v) for k, v in arrays.items()}  # noqa: E731
        variables = traverse_util.unflatten_dict(as_jax(load_file(str(directory / "variables.safetensors"))), sep="/")
        references = None
        if meta["num_references"] is not None:
            arrays = as_jax(load_file(str(directory / "references.safetensors")))
            references = model.References(tokens=arrays["tokens"], keys=arrays.get("keys"), values=arrays.get("values"))
        return cls(model.EffGRot(**meta["net"]), variables, encoder, meta["crop_size"], references)


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _atomic_safetensors(path: Path, arrays: dict) -> None:
    _atomic_write(path, save({k: np.ascontiguousarray(np.asarray(v)) for k, v in arrays.items()}))
