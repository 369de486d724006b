"""Layers shared by the encoders (NHWC activations, HWIO kernels) and PyTorch-layout conversion.

Encoder params are flat dicts keyed by the PyTorch state-dict names, e.g. `'3.conv.0.weight'`,
with conv kernels transposed to HWIO and linear weights to (in, out).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def conv2d(x, params, name: str, stride: int = 1, padding=None):
    """(B, H, W, Cin) -> (B, H', W', Cout) with kernel `params[name.weight]` (kh, kw, Cin, Cout), optional bias.

    `padding` defaults to PyTorch's `padding=k // 2` on every side.
    """
    kernel = params[f"{name}.weight"]
    if padding is None:
        padding = tuple((k // 2, k // 2) for k in kernel.shape[:2])
    y = jax.lax.conv_general_dilated(x, kernel, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))
    bias = params.get(f"{name}.bias")
    return y if bias is None else y + bias


def group_norm(x, params, name: str, groups: int, eps: float):
    """torch.nn.GroupNorm on (B, H, W, C): biased variance over (H, W, C/groups)."""
    b, h, w, c = x.shape
    grouped = x.reshape(b, h, w, groups, c // groups)
    mean = grouped.mean(axis=(1, 2, 4), keepdims=True)
    var = jnp.square(grouped - mean).mean(axis=(1, 2, 4), keepdims=True)
    normed = ((grouped - mean) * jax.lax.rsqrt(var + eps)).reshape(b, h, w, c)
    return normed * params[f"{name}.weight"] + params[f"{name}.bias"]


def map_in_chunks(fn, images, max_chunk: int = 4):
    """fn over (B, ...) in sequential chunks of the largest divisor of B <= `max_chunk`.

    On the CPU a whole batch of 64x64 activations overflows the caches; small chunks keep them
    resident (measured: about 20% less time per image at batch 30, same results).
    """
    batch = images.shape[0]
    chunk = max(d for d in range(1, max_chunk + 1) if batch % d == 0)
    if chunk == batch:
        return fn(images)
    out = jax.lax.map(fn, images.reshape(batch // chunk, chunk, *images.shape[1:]))
    return out.reshape(batch, *out.shape[2:])


def to_jax_layout(state_dict: dict[str, np.ndarray]) -> dict[str, jnp.ndarray]:
    """PyTorch layout -> ours, float32: conv (O, I, kh, kw) -> (kh, kw, I, O); linear (O, I) -> (I, O)."""
    params = {}
    for key, value in state_dict.items():
        value = np.asarray(value, np.float32)
        if value.ndim == 4:
            value = value.transpose(2, 3, 1, 0)
        elif value.ndim == 2:
            value = value.T
        params[key] = jnp.asarray(value)
    return params


def check_state_dict(state_dict: dict[str, np.ndarray], expected_shapes: dict[str, tuple], what: str) -> None:
    """Raises ValueError unless `state_dict` has exactly `expected_shapes` (PyTorch layout)."""
    missing = sorted(set(expected_shapes) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected_shapes))
    wrong = sorted(
        k for k in set(expected_shapes) & set(state_dict) if tuple(state_dict[k].shape) != tuple(expected_shapes[k])
    )
    if missing or unexpected or wrong:
        details = [
            f"missing {missing[:5]}" if missing else "",
            f"unexpected {unexpected[:5]}" if unexpected else "",
            "wrong shapes "
            + ", ".join(f"{k}: {tuple(state_dict[k].shape)} != {tuple(expected_shapes[k])}" for k in wrong[:5])
            if wrong
            else "",
        ]
        raise ValueError(f"weights do not match the {what} layout: " + "; ".join(d for d in details if d))


def random_state_dict(key, shapes: dict[str, tuple]) -> dict[str, np.ndarray]:
    """PyTorch's default init in PyTorch layout: U(+-1/sqrt(fan_in)) for conv/linear weights and their
    biases; ones and zeros for norm layers (those whose weight is 1-D)."""
    fan_in = {
        k[: -len(".weight")]: int(np.prod(s[1:])) for k, s in shapes.items() if k.endswith(".weight") and len(s) > 1
    }
    names = sorted(shapes)
    # One draw for all tensors: one compilation instead of one per shape.
    sizes = [int(np.prod(shapes[n])) for n in names]
    uniform = np.asarray(jax.random.uniform(key, (sum(sizes),), jnp.float32, -1.0, 1.0))
    state, start = {}, 0
    for name, size in zip(names, sizes):
        layer, kind = name.rsplit(".", 1)
        if layer in fan_in:
            state[name] = uniform[start : start + size].reshape(shapes[name]) / np.sqrt(fan_in[layer])
        else:
            state[name] = np.full(shapes[name], 1.0 if kind == "weight" else 0.0, np.float32)
        start += size
    return state
