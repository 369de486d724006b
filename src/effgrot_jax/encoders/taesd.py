"""TAESD-family encoders (the paper's "Distilled VAE"): taesd, taesdxl (4 ch), taesd3, taef1 (16 ch), taef2 (32 ch).

Layout (PyTorch `nn.Sequential` indices of the original `*_encoder.pth`): `0` conv 3->64; `1` Block;
`2, 6, 10` stride-2 convs without bias, each followed by three Blocks; `14` conv 64->C.
A Block is three 3x3 convs with ReLU between, identity skip, ReLU after the sum; with the
group-norm pool branch (taef2, last three Blocks) `x = x + pool(x)` comes first.
"""

from __future__ import annotations

import jax

from effgrot_jax.encoders.layers import (
    check_state_dict,
    conv2d,
    group_norm,
    map_in_chunks,
    random_state_dict,
    to_jax_layout,
)

WIDTH = 64
POOL_GROUPS, POOL_EXPANSION, POOL_EPS = 4, 4, 1e-5
_DOWNSAMPLE = (2, 6, 10)
_BLOCKS = (1, 3, 4, 5, 7, 8, 9, 11, 12, 13)
_POOL_BLOCKS = (11, 12, 13)
_OUT = 14
# Published variants: latent channels and whether the last Blocks have the pool branch.
VARIANTS = {
    "taesd": (4, False),
    "taesdxl": (4, False),
    "taesd3": (16, False),
    "taef1": (16, False),
    "taef2": (32, True),
}


def param_shapes(latent_channels: int, pool: bool) -> dict[str, tuple]:
    """PyTorch state-dict key -> shape of the original encoder file."""
    conv3 = lambda i, o: (o, i, 3, 3)  # noqa: E731
    shapes = {
        "0.weight": conv3(3, WIDTH),
        "0.bias": (WIDTH,),
        f"{_OUT}.weight": conv3(WIDTH, latent_channels),
        f"{_OUT}.bias": (latent_channels,),
    }
    shapes.update({f"{i}.weight": conv3(WIDTH, WIDTH) for i in _DOWNSAMPLE})
    for i in _BLOCKS:
        for j in (0, 2, 4):
            shapes.update({f"{i}.conv.{j}.weight": conv3(WIDTH, WIDTH), f"{i}.conv.{j}.bias": (WIDTH,)})
        if pool and i in _POOL_BLOCKS:
            hidden = WIDTH * POOL_EXPANSION
            shapes.update(
                {
                    f"{i}.pool.0.weight": (hidden, WIDTH, 1, 1),
                    f"{i}.pool.1.weight": (hidden,),
                    f"{i}.pool.1.bias": (hidden,),
                    f"{i}.pool.3.weight": (WIDTH, hidden, 1, 1),
                }
            )
    return shapes


def _block(x, params, i: int):
    if f"{i}.pool.0.weight" in params:
        pooled = conv2d(x, params, f"{i}.pool.0")
        pooled = jax.nn.relu(group_norm(pooled, params, f"{i}.pool.1", POOL_GROUPS, POOL_EPS))
        x = x + conv2d(pooled, params, f"{i}.pool.3")
    h = jax.nn.relu(conv2d(x, params, f"{i}.conv.0"))
    h = jax.nn.relu(conv2d(h, params, f"{i}.conv.2"))
    return jax.nn.relu(conv2d(h, params, f"{i}.conv.4") + x)


def _encode(params, images):
    x = conv2d(images, params, "0")
    for i in range(1, _OUT):
        x = conv2d(x, params, str(i), stride=2) if i in _DOWNSAMPLE else _block(x, params, i)
    return conv2d(x, params, str(_OUT))


@jax.jit
def apply(params, images):
    """images (B, H, W, 3) in [0, 1] -> latents (B, H/8, W/8, C). The variant is read off `params`."""
    return map_in_chunks(lambda chunk: _encode(params, chunk), images)


def _strip_diffusers_prefix(state_dict):
    """diffusers `AutoencoderTiny` keys `encoder.layers.N.*` -> original `N.*`; decoder keys are dropped."""
    prefix = "encoder.layers."
    if not any(k.startswith(prefix) for k in state_dict):
        return state_dict
    return {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}


def infer_variant(state_dict) -> tuple[int, bool]:
    """(latent_channels, pool) read from the keys and shapes of an encoder state dict (original or diffusers)."""
    state_dict = _strip_diffusers_prefix(state_dict)
    out = state_dict.get(f"{_OUT}.weight")
    if out is None or len(out.shape) != 4:
        raise ValueError(
            f"not a TAESD encoder state dict: no 4-D `{_OUT}.weight` (keys start {sorted(state_dict)[:4]})"
        )
    return int(out.shape[0]), f"{_POOL_BLOCKS[0]}.pool.0.weight" in state_dict


def params_from_state_dict(state_dict) -> dict:
    """Checks a TAESD encoder state dict (original `N.*` or diffusers `encoder.layers.N.*`) and converts it."""
    state_dict = _strip_diffusers_prefix(state_dict)
    latent_channels, pool = infer_variant(state_dict)
    check_state_dict(
        state_dict, param_shapes(latent_channels, pool), f"TAESD encoder ({latent_channels} ch, pool={pool})"
    )
    return to_jax_layout(state_dict)


def random_params(key, latent_channels: int, pool: bool) -> dict:
    return to_jax_layout(random_state_dict(key, param_shapes(latent_channels, pool)))
