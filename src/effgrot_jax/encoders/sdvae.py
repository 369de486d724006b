"""Stable Diffusion v1.5 VAE encoder (diffusers `AutoencoderKL` `encoder` + `quant_conv`), posterior mean x 0.18215.

Params keep the diffusers key names (`encoder.down_blocks.0.resnets.0.conv1.weight`, ...).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from effgrot_jax.encoders.layers import (
    check_state_dict,
    conv2d,
    group_norm,
    map_in_chunks,
    random_state_dict,
    to_jax_layout,
)

BLOCK_CHANNELS = (128, 256, 512, 512)
LAYERS_PER_BLOCK = 2
LATENT_CHANNELS = 4
GROUPS, EPS = 32, 1e-6
SCALING_FACTOR = 0.18215
_ATTN = "encoder.mid_block.attentions.0"
_OLD_ATTENTION_NAMES = {"query": "to_q", "key": "to_k", "value": "to_v", "proj_attn": "to_out.0"}


def _resnet_shapes(name: str, cin: int, cout: int) -> dict[str, tuple]:
    shapes = {
        f"{name}.norm1.weight": (cin,),
        f"{name}.norm1.bias": (cin,),
        f"{name}.conv1.weight": (cout, cin, 3, 3),
        f"{name}.conv1.bias": (cout,),
        f"{name}.norm2.weight": (cout,),
        f"{name}.norm2.bias": (cout,),
        f"{name}.conv2.weight": (cout, cout, 3, 3),
        f"{name}.conv2.bias": (cout,),
    }
    if cin != cout:
        shapes.update({f"{name}.conv_shortcut.weight": (cout, cin, 1, 1), f"{name}.conv_shortcut.bias": (cout,)})
    return shapes


def param_shapes() -> dict[str, tuple]:
    """diffusers state-dict key -> shape, for `encoder.*` and `quant_conv.*`."""
    c0, top = BLOCK_CHANNELS[0], BLOCK_CHANNELS[-1]
    shapes = {"encoder.conv_in.weight": (c0, 3, 3, 3), "encoder.conv_in.bias": (c0,)}
    cin = c0
    for i, cout in enumerate(BLOCK_CHANNELS):
        for j in range(LAYERS_PER_BLOCK):
            shapes.update(_resnet_shapes(f"encoder.down_blocks.{i}.resnets.{j}", cin if j == 0 else cout, cout))
        if i < len(BLOCK_CHANNELS) - 1:
            name = f"encoder.down_blocks.{i}.downsamplers.0.conv"
            shapes.update({f"{name}.weight": (cout, cout, 3, 3), f"{name}.bias": (cout,)})
        cin = cout
    for j in range(2):
        shapes.update(_resnet_shapes(f"encoder.mid_block.resnets.{j}", top, top))
    shapes.update({f"{_ATTN}.group_norm.weight": (top,), f"{_ATTN}.group_norm.bias": (top,)})
    for proj in ("to_q", "to_k", "to_v", "to_out.0"):
        shapes.update({f"{_ATTN}.{proj}.weight": (top, top), f"{_ATTN}.{proj}.bias": (top,)})
    moments = 2 * LATENT_CHANNELS
    shapes.update(
        {
            "encoder.conv_norm_out.weight": (top,),
            "encoder.conv_norm_out.bias": (top,),
            "encoder.conv_out.weight": (moments, top, 3, 3),
            "encoder.conv_out.bias": (moments,),
            "quant_conv.weight": (moments, moments, 1, 1),
            "quant_conv.bias": (moments,),
        }
    )
    return shapes


def _resnet(x, params, name: str):
    h = conv2d(jax.nn.silu(group_norm(x, params, f"{name}.norm1", GROUPS, EPS)), params, f"{name}.conv1")
    h = conv2d(jax.nn.silu(group_norm(h, params, f"{name}.norm2", GROUPS, EPS)), params, f"{name}.conv2")
    skip = conv2d(x, params, f"{name}.conv_shortcut") if f"{name}.conv_shortcut.weight" in params else x
    return skip + h


def _attention(x, params):
    """Single-head self-attention over the H*W positions, residual."""
    b, h, w, c = x.shape
    tokens = group_norm(x, params, f"{_ATTN}.group_norm", GROUPS, EPS).reshape(b, h * w, c)
    q, k, v = (tokens @ params[f"{_ATTN}.{p}.weight"] + params[f"{_ATTN}.{p}.bias"] for p in ("to_q", "to_k", "to_v"))
    weights = jax.nn.softmax(jnp.einsum("bqc,bkc->bqk", q, k) * c**-0.5, axis=-1)
    out = jnp.einsum("bqk,bkc->bqc", weights, v) @ params[f"{_ATTN}.to_out.0.weight"] + params[f"{_ATTN}.to_out.0.bias"]
    return x + out.reshape(b, h, w, c)


def _encode(params, images):
    x = conv2d(2.0 * images - 1.0, params, "encoder.conv_in")
    for i in range(len(BLOCK_CHANNELS)):
        for j in range(LAYERS_PER_BLOCK):
            x = _resnet(x, params, f"encoder.down_blocks.{i}.resnets.{j}")
        if i < len(BLOCK_CHANNELS) - 1:
            # diffusers pads (0, 1, 0, 1), then a stride-2 conv without padding.
            x = conv2d(x, params, f"encoder.down_blocks.{i}.downsamplers.0.conv", stride=2, padding=((0, 1), (0, 1)))
    x = _resnet(x, params, "encoder.mid_block.resnets.0")
    x = _attention(x, params)
    x = _resnet(x, params, "encoder.mid_block.resnets.1")
    x = jax.nn.silu(group_norm(x, params, "encoder.conv_norm_out", GROUPS, EPS))
    moments = conv2d(conv2d(x, params, "encoder.conv_out"), params, "quant_conv")
    return moments[..., :LATENT_CHANNELS] * SCALING_FACTOR


@jax.jit
def apply(params, images):
    """images (B, H, W, 3) in [0, 1] -> scaled posterior mean (B, H/8, W/8, 4)."""
    return map_in_chunks(lambda chunk: _encode(params, chunk), images)


def _normalise_keys(state_dict):
    """Keeps `encoder.*`/`quant_conv.*`; renames old attention keys; 1x1-conv attention weights -> linear."""
    out = {}
    for key, value in state_dict.items():
        if not key.startswith(("encoder.", "quant_conv.")):
            continue
        if key.startswith(_ATTN + "."):
            proj, kind = key[len(_ATTN) + 1 :].rsplit(".", 1)
            key = f"{_ATTN}.{_OLD_ATTENTION_NAMES.get(proj, proj)}.{kind}"
            if kind == "weight" and value.ndim == 4:
                value = value.reshape(value.shape[:2])
        out[key] = value
    return out


def params_from_state_dict(state_dict) -> dict:
    """Checks a diffusers SD1.5 VAE state dict (new or old attention names) and converts its encoder part."""
    state_dict = _normalise_keys(state_dict)
    check_state_dict(state_dict, param_shapes(), "SD1.5 VAE encoder")
    return to_jax_layout(state_dict)


def random_params(key) -> dict:
    return to_jax_layout(random_state_dict(key, param_shapes()))
