"""Initialise the Eff-GRot transformer from a DINOv2 ViT checkpoint (the paper uses ViT-S/14).

Official key layout: ``blocks.N.{norm1,norm2}.{weight,bias}``, ``blocks.N.attn.{qkv,proj}.{weight,bias}``,
``blocks.N.ls{1,2}.gamma``, ``blocks.N.mlp.{fc1,fc2}.{weight,bias}``, ``norm.{weight,bias}``.
Only the transformer blocks and the final norm are used. The image embeddings
(``patch_embed``, ``cls_token``, ``pos_embed``, ``mask_token``, ``register_tokens``) are not:
Eff-GRot's tokens are projected latents, one per image, with no positional embedding.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from effgrot_jax.state_dicts import load_state_dict

UNUSED_PREFIXES = ("patch_embed.", "cls_token", "pos_embed", "mask_token", "register_tokens")

# (checkpoint name inside blocks.N, our name inside blocks_N, flax leaf, is a torch Linear weight)
_BLOCK_TENSORS = [
    ("norm1.weight", "norm1", "scale", False),
    ("norm1.bias", "norm1", "bias", False),
    ("attn.qkv.weight", "attn_qkv", "kernel", True),
    ("attn.qkv.bias", "attn_qkv", "bias", False),
    ("attn.proj.weight", "attn_proj", "kernel", True),
    ("attn.proj.bias", "attn_proj", "bias", False),
    ("ls1.gamma", "ls1", None, False),
    ("norm2.weight", "norm2", "scale", False),
    ("norm2.bias", "norm2", "bias", False),
    ("mlp.fc1.weight", "mlp_fc1", "kernel", True),
    ("mlp.fc1.bias", "mlp_fc1", "bias", False),
    ("mlp.fc2.weight", "mlp_fc2", "kernel", True),
    ("mlp.fc2.bias", "mlp_fc2", "bias", False),
    ("ls2.gamma", "ls2", None, False),
]


def read_state_dict(path) -> dict[str, np.ndarray]:
    """A ``.safetensors`` file or a torch ``.pth`` state dict (read without torch) as numpy arrays."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"load_dinov2: checkpoint `path` {str(path)!r} is not a file")
    return load_state_dict(path)


def load_dinov2(path, variables: dict, *, truncate: bool = False) -> dict:
    """Returns ``variables`` with the net's ``blocks_N`` and final ``norm`` taken from a DINOv2 checkpoint.

    The net's depth must equal the checkpoint's number of blocks, or, with ``truncate=True``, be
    smaller (its first blocks are used). Every tensor's shape must match the net's parameter
    (a ViT-S/14 checkpoint needs ``embed_dim=384, num_heads=6, mlp_ratio=4``); otherwise a
    ValueError names the tensor. Head count is not stored in the checkpoint: it must match by config.
    """
    state = read_state_dict(path)
    unexpected = sorted(
        k for k in state if not (k.startswith("blocks.") or k.startswith("norm.") or k.startswith(UNUSED_PREFIXES))
    )
    if unexpected:
        raise ValueError(f"load_dinov2: {path} has keys outside the DINOv2 layout: {unexpected[:5]}")
    ckpt_depth = len({k.split(".")[1] for k in state if k.startswith("blocks.")})
    params = jax.tree_util.tree_map(np.asarray, variables["params"])
    depth = len([k for k in params if k.startswith("blocks_")])
    if depth > ckpt_depth or (depth < ckpt_depth and not truncate):
        raise ValueError(
            f"load_dinov2: the net has depth {depth} but {path} has {ckpt_depth} blocks"
            + ("" if depth > ckpt_depth else "; pass truncate=True to use the first ones")
        )

    def take(key: str, target: np.ndarray, transpose: bool) -> np.ndarray:
        if key not in state:
            raise ValueError(f"load_dinov2: {path} is missing `{key}`")
        value = np.asarray(state[key], np.float32)
        value = value.T if transpose else value
        if value.shape != target.shape:
            raise ValueError(
                f"load_dinov2: `{key}` has shape {value.shape} (as our parameter), the net expects {target.shape}"
            )
        return value.astype(target.dtype)

    for i in range(depth):
        block = params[f"blocks_{i}"]
        for ckpt_name, ours, leaf, transpose in _BLOCK_TENSORS:
            key = f"blocks.{i}.{ckpt_name}"
            if leaf is None:
                block[ours] = take(key, block[ours], transpose)
            else:
                block[ours][leaf] = take(key, block[ours][leaf], transpose)
    params["norm"]["scale"] = take("norm.weight", params["norm"]["scale"], False)
    params["norm"]["bias"] = take("norm.bias", params["norm"]["bias"], False)
    return {**variables, "params": jax.tree_util.tree_map(jax.numpy.asarray, params)}
