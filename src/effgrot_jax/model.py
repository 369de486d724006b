"""The Eff-GRot network: a set transformer over reference and query latents that regresses 6D rotations.

Tokens: every latent ``(h, w, C)`` is standardised per channel with ``variables['latent_stats']``
(fixed, measured on the training set), optionally modulated by a small latent stem
(``stem_width > 0``: per position a scale and shift computed from that position and the whole
crop's mean, so the token can weigh object positions apart from background ones), flattened and
projected linearly to ``embed_dim``.
References add ``MLP_rot(6D(R))``; queries add a learnable mask vector. There is no positional
embedding (references are a set). A pre-LN transformer (ViT-S by default, LayerScale as in
DINOv2), a final LayerNorm and a two-layer head map each query token to 6D, then Gram-Schmidt.

Attention ``'query_isolation'`` (default): references attend to references only and each query to
the references and to itself. A query's prediction is then independent of the other queries, and
the references' per-layer keys/values are computed once per object (:func:`onboard`).
``'full'``: every token attends to every token (ablation).

Retrieval head (``retrieval_dim > 0``, query isolation only): beside the 6D head, the final
LayerNorm's outputs of references and queries are projected to unit vectors, and each query scores
every reference by a scaled cosine (:func:`forward` returns the scores, ``(Q, K)``; training
teaches them to pick the reference nearest in rotation). Onboarding stores the references'
vectors, so :func:`predict` returns the scores at the cost of one (Q, K) product.

Contract (docs/DESIGN.md): :func:`init_variables`, :func:`forward_6d` (training, one object),
:func:`onboard` -> :class:`References`, :func:`predict`. All are pure and jittable; callers
``jax.vmap`` over objects. They validate their input when called with concrete arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct, traverse_util

from effgrot_jax import rotations, validation

ATTENTION_MODES = ("query_isolation", "full")
_LN_EPS = 1e-6  # DINOv2's LayerNorm epsilon


def _gelu(x: jax.Array) -> jax.Array:
    return nn.gelu(x, approximate=False)  # exact GELU, as torch.nn.GELU in DINOv2


class Block(nn.Module):
    """Pre-LN transformer block with LayerScale; parameter names mirror DINOv2's ``blocks.N``."""

    embed_dim: int
    num_heads: int
    mlp_ratio: float
    layerscale_init: float
    dtype: jnp.dtype

    def setup(self):
        d = self.embed_dim
        dense = lambda n, name: nn.Dense(n, dtype=self.dtype, name=name)  # noqa: E731
        self.norm1 = nn.LayerNorm(epsilon=_LN_EPS, dtype=self.dtype)
        self.attn_qkv = dense(3 * d, "attn_qkv")
        self.attn_proj = dense(d, "attn_proj")
        self.ls1 = self.param("ls1", nn.initializers.constant(self.layerscale_init), (d,))
        self.norm2 = nn.LayerNorm(epsilon=_LN_EPS, dtype=self.dtype)
        self.mlp_fc1 = dense(int(round(d * self.mlp_ratio)), "mlp_fc1")
        self.mlp_fc2 = dense(d, "mlp_fc2")
        self.ls2 = self.param("ls2", nn.initializers.constant(self.layerscale_init), (d,))

    def qkv(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(N, d) -> queries, keys, values, each (N, H, d/H); the queries are pre-scaled."""
        n = x.shape[0]
        qkv = self.attn_qkv(self.norm1(x)).reshape(n, 3, self.num_heads, self.embed_dim // self.num_heads)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        return q * (q.shape[-1] ** -0.5), k, v

    def residual_updates(self, x: jax.Array, attended: jax.Array) -> jax.Array:
        """Residual updates after attention: x (N, d), attended values (N, H, d/H) -> (N, d)."""
        x = x + self.ls1 * self.attn_proj(attended.reshape(x.shape[0], self.embed_dim))
        return x + self.ls2 * self.mlp_fc2(_gelu(self.mlp_fc1(self.norm2(x))))

    def __call__(self, x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """x (N, d), mask (N, N) bool (row attends to column) -> (N, d), attention (N, H, N)."""
        return self.attend(x, *self.qkv(x), mask)

    def attend(self, x, q, k, v, mask) -> tuple[jax.Array, jax.Array]:
        """Masked attention from precomputed q, k, v (N, H, d/H), then the residual updates."""
        logits = jnp.einsum("nhc,mhc->hnm", q, k).astype(jnp.float32)
        weights = jax.nn.softmax(jnp.where(mask[None], logits, -jnp.inf), axis=-1)
        attended = jnp.einsum("hnm,mhc->nhc", weights.astype(v.dtype), v)
        return self.residual_updates(x, attended), jnp.swapaxes(weights, 0, 1)

    def isolated_query(self, x: jax.Array, ref_keys: jax.Array, ref_values: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Query tokens x (Q, d) attending to cached references (K, H, d/H) and to themselves.

        Returns (Q, d) and the attention over the K references and self, (Q, H, K + 1).
        """
        q, k, v = self.qkv(x)
        ref_logits = jnp.einsum("qhc,khc->qhk", q, ref_keys)
        self_logit = jnp.sum(q * k, axis=-1, keepdims=True)
        weights = jax.nn.softmax(jnp.concatenate([ref_logits, self_logit], -1).astype(jnp.float32), axis=-1)
        weights_v = weights.astype(v.dtype)
        attended = jnp.einsum("qhk,khc->qhc", weights_v[..., :-1], ref_values) + weights_v[..., -1:] * v
        return self.residual_updates(x, attended), weights


class LatentStem(nn.Module):
    """Standardised latents (N, h, w, C) -> the same latents, scaled and shifted per position.

    ``x * (1 + scale) + shift``, with (scale, shift) from a per-position MLP that also sees the
    mean of its first layer over all positions (the crop's context); the last layer starts at
    zero, so the stem starts as the identity. Per-position layers rather than 3x3 convolutions:
    on XLA's CPU backend those made a training step about twice as slow (train_benchmark).
    """

    width: int
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        dense = functools.partial(nn.Dense, dtype=self.dtype)
        h = _gelu(dense(self.width, name="fc1")(x))
        context = jnp.mean(h, axis=(1, 2), keepdims=True)
        h = _gelu(dense(self.width, name="fc2")(h) + dense(self.width, use_bias=False, name="context")(context))
        scale, shift = jnp.split(dense(2 * channels, kernel_init=nn.initializers.zeros, name="modulation")(h), 2, -1)
        return x * (1 + scale) + shift


@struct.dataclass
class References:
    """Onboarded references of one object (add a leading axis to batch objects).

    tokens: (K, d) embedded reference tokens (the transformer's input).
    keys, values: (depth, K, H, d/H) per-layer keys/values under ``'query_isolation'``;
    ``None`` under ``'full'``, where predict reruns the full pass from ``tokens``.
    retrieval: (K, r) the retrieval head's unit vectors; ``None`` without one.
    """

    tokens: jax.Array
    keys: jax.Array | None
    values: jax.Array | None
    retrieval: jax.Array | None = None


class EffGRot(nn.Module):
    """Eff-GRot network. Fields (all from ``config.model``, see :func:`net_from_config`):

    embed_dim: token width d (ViT-S: 384). depth: number of blocks (12). num_heads: 6.
    mlp_ratio: hidden width of the block MLP / d (4). layerscale_init: initial LayerScale gamma
    (1.0 for training from scratch; DINOv2 uses 1e-5, and :func:`effgrot_jax.dinov2.load_dinov2`
    overwrites the gammas anyway). attention: ``'query_isolation'`` or ``'full'``.
    dtype: compute dtype name (``'float32'``, ``'bfloat16'``); parameters stay float32.
    stem_width: hidden width of the latent stem (:class:`LatentStem`; its last layer outputs a scale
    and a shift per latent channel and starts at zero, so a net with a stem starts out computing
    exactly what the same net without one computes); 0: no stem.
    retrieval_dim: width of the retrieval head's unit vectors (see the module docstring); 0: none.

    Use the module functions of this file rather than ``apply`` directly: they standardise the
    latents with ``variables['latent_stats']``.
    """

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    layerscale_init: float = 1.0
    attention: str = "query_isolation"
    dtype: str = "float32"
    stem_width: int = 0
    retrieval_dim: int = 0

    def __post_init__(self):
        if self.stem_width < 0 or self.retrieval_dim < 0:
            raise ValueError(
                f"EffGRot: stem_width and retrieval_dim must be >= 0, got {self.stem_width}, {self.retrieval_dim}"
            )
        if self.retrieval_dim and self.attention != "query_isolation":
            raise ValueError("EffGRot: the retrieval head (retrieval_dim > 0) needs attention='query_isolation'")
        if self.embed_dim <= 0 or self.depth <= 0 or self.num_heads <= 0:
            raise ValueError(
                f"EffGRot: embed_dim, depth, num_heads must be positive, got {self.embed_dim}, {self.depth}, {self.num_heads}"
            )
        if self.embed_dim % self.num_heads:
            raise ValueError(f"EffGRot: embed_dim={self.embed_dim} must be divisible by num_heads={self.num_heads}")
        if self.attention not in ATTENTION_MODES:
            raise ValueError(f"EffGRot: attention must be one of {ATTENTION_MODES}, got {self.attention!r}")
        jnp.dtype(self.dtype)  # raises TypeError on an unknown dtype name
        super().__post_init__()

    def setup(self):
        d, dt = self.embed_dim, jnp.dtype(self.dtype)
        self.stem = LatentStem(self.stem_width, dt) if self.stem_width else None
        self.latent_proj = nn.Dense(d, dtype=dt)
        self.rot_fc1 = nn.Dense(d, dtype=dt)
        self.rot_fc2 = nn.Dense(d, dtype=dt)
        self.mask_token = self.param("mask_token", nn.initializers.normal(0.02), (d,))
        self.blocks = [
            Block(d, self.num_heads, self.mlp_ratio, self.layerscale_init, dt, name=f"blocks_{i}")
            for i in range(self.depth)
        ]
        self.norm = nn.LayerNorm(epsilon=_LN_EPS, dtype=dt)
        self.head_fc1 = nn.Dense(d, dtype=dt)
        self.head_fc2 = nn.Dense(6, dtype=jnp.float32)
        if self.retrieval_dim:
            self.retrieval_proj = nn.Dense(self.retrieval_dim, dtype=dt)
            self.retrieval_log_scale = self.param("retrieval_log_scale", nn.initializers.constant(math.log(10.0)), ())

    def embed_references(self, latents: jax.Array, ref_rotations: jax.Array) -> jax.Array:
        """Standardised latents (K, h, w, C), rotations (K, 3, 3) -> tokens (K, d)."""
        rot_embedding = self.rot_fc2(_gelu(self.rot_fc1(rotations.matrix_to_rot6d(ref_rotations))))
        return self.latent_tokens(latents) + rot_embedding

    def embed_queries(self, latents: jax.Array) -> jax.Array:
        """Standardised latents (Q, h, w, C) -> tokens (Q, d)."""
        return self.latent_tokens(latents) + self.mask_token

    def latent_tokens(self, latents: jax.Array) -> jax.Array:
        """Standardised latents (N, h, w, C) -> (N, d), before the rotation embedding or mask token."""
        if self.stem is not None:
            latents = self.stem(latents)
        return self.latent_proj(latents.reshape(latents.shape[0], -1))

    def head(self, tokens: jax.Array) -> jax.Array:
        """Transformer outputs (Q, d) -> 6D (Q, 6) float32."""
        return self.head_fc2(_gelu(self.head_fc1(self.norm(tokens)))).astype(jnp.float32)

    def retrieval_vectors(self, tokens: jax.Array) -> jax.Array:
        """Transformer outputs (N, d) -> unit vectors (N, retrieval_dim) float32."""
        vectors = self.retrieval_proj(self.norm(tokens)).astype(jnp.float32)
        return vectors / jnp.linalg.norm(vectors, axis=-1, keepdims=True).clip(1e-6)

    def retrieval_scores(self, query_vectors: jax.Array, ref_vectors: jax.Array) -> jax.Array:
        """Unit vectors (Q, r), (K, r) -> scaled cosines (Q, K); the scale is learnt, at most 100."""
        return jnp.exp(jnp.minimum(self.retrieval_log_scale, math.log(100.0))) * query_vectors @ ref_vectors.T

    def transform(self, tokens: jax.Array, num_refs: int) -> tuple[jax.Array, jax.Array]:
        """One pass over tokens (K + Q, d), references first -> outputs (K + Q, d), last attention (K+Q, H, K+Q)."""
        n = tokens.shape[0]
        if self.attention == "full":
            mask = jnp.ones((n, n), bool)
        else:
            col = jnp.arange(n)
            mask = (col[None, :] < num_refs) | (col[:, None] == col[None, :])
        attention = None
        for block in self.blocks:
            tokens, attention = block(tokens, mask)
        return tokens, attention

    def __call__(self, ref_latents, ref_rotations, query_latents):
        """Training path on standardised latents: (K,h,w,C), (K,3,3), (Q,h,w,C) -> 6D (Q, 6) and
        the retrieval scores (Q, K) (None without a retrieval head)."""
        k = ref_latents.shape[0]
        refs = self.embed_references(ref_latents, ref_rotations)
        tokens, _ = self.transform(jnp.concatenate([refs, self.embed_queries(query_latents)]), k)
        scores = None
        if self.retrieval_dim:
            vectors = self.retrieval_vectors(tokens)
            scores = self.retrieval_scores(vectors[k:], vectors[:k])
        return self.head(tokens[k:]), scores

    def reference_keys_values(self, ref_tokens: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        """Isolation only: reference tokens (K, d) -> per-layer keys, values (depth, K, H, d/H) and
        the retrieval vectors (K, r) (None without a retrieval head)."""
        keys, values = [], []
        mask = jnp.ones((ref_tokens.shape[0],) * 2, bool)
        x = ref_tokens
        for block in self.blocks:
            q, k, v = block.qkv(x)
            keys.append(k)
            values.append(v)
            x, _ = block.attend(x, q, k, v, mask)
        return jnp.stack(keys), jnp.stack(values), self.retrieval_vectors(x) if self.retrieval_dim else None

    def predict_isolated(self, query_latents, ref_keys, ref_values, ref_vectors=None):
        """Standardised query latents (Q,h,w,C), cached keys/values (and retrieval vectors) -> 6D (Q, 6),
        last attention (Q, H, K+1), retrieval scores (Q, K) or None."""
        x = self.embed_queries(query_latents)
        weights = None
        for i, block in enumerate(self.blocks):
            x, weights = block.isolated_query(x, ref_keys[i], ref_values[i])
        scores = None if ref_vectors is None else self.retrieval_scores(self.retrieval_vectors(x), ref_vectors)
        return self.head(x), weights, scores

    def predict_full(self, ref_tokens, query_latents) -> tuple[jax.Array, jax.Array]:
        """Full pass from stored reference tokens -> 6D (Q, 6), last attention of queries (Q, H, K+Q)."""
        k = ref_tokens.shape[0]
        tokens, attention = self.transform(jnp.concatenate([ref_tokens, self.embed_queries(query_latents)]), k)
        return self.head(tokens[k:]), attention[k:]


def net_from_config(config_model: ml_collections.ConfigDict) -> EffGRot:
    """Builds the net from ``config.model``: keys ``embed_dim, depth, num_heads, mlp_ratio,
    layerscale_init, attention, dtype, stem_width, retrieval_dim`` (missing keys take the EffGRot
    defaults; unknown keys raise)."""
    names = {f.name for f in dataclasses.fields(EffGRot) if f.name not in ("parent", "name")}
    given = dict(config_model)
    unknown = sorted(set(given) - names)
    if unknown:
        raise ValueError(f"config.model: unknown keys {unknown}; known: {sorted(names)}")
    return EffGRot(**given)


def net_fields(net: EffGRot) -> dict:
    """The net's configuration fields as a JSON-able dict (inverse of ``EffGRot(**fields)``)."""
    return {f.name: getattr(net, f.name) for f in dataclasses.fields(EffGRot) if f.name not in ("parent", "name")}


def init_variables(net: EffGRot, key: jax.Array, latent_shape: tuple[int, int, int]) -> dict:
    """Random parameters for latents of shape (h, w, C); ``latent_stats`` mean 0, std 1."""
    h, w, c = latent_shape
    latents = jnp.zeros((1, h, w, c), jnp.float32)
    params = jax.jit(net.init)(key, latents, jnp.eye(3)[None], latents)["params"]
    return {"params": params, "latent_stats": {"mean": jnp.zeros((c,)), "std": jnp.ones((c,))}}


def _standardise(variables: dict, latents: jax.Array) -> jax.Array:
    stats = variables["latent_stats"]
    return (jnp.asarray(latents, jnp.float32) - stats["mean"]) / stats["std"]


def _is_concrete(*xs) -> bool:
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def latent_channels(variables: dict) -> int:
    """C of the latents (h, w, C) these variables were built for."""
    return int(variables["latent_stats"]["mean"].shape[0])


def latent_features(variables: dict) -> int:
    """h * w * C of the latents these variables were built for (the input width of ``latent_proj``)."""
    return int(variables["params"]["latent_proj"]["kernel"].shape[0])


def _check_latents(variables: dict, latents, name: str) -> None:
    """Concrete inputs only: rank, finiteness, and the (h, w, C) the net was built for."""
    latents = validation.check_latents(latents, name)
    channels, in_features = latent_channels(variables), latent_features(variables)
    if latents.shape[-1] != channels or math.prod(latents.shape[1:]) != in_features:
        raise ValueError(
            f"`{name}` has latent shape {latents.shape[1:]}, but the net was built for {channels} channels "
            f"and h*w*C = {in_features}"
        )


def _check_references(variables: dict, ref_latents, ref_rotations) -> None:
    if _is_concrete(ref_latents, ref_rotations):
        _check_latents(variables, ref_latents, "ref_latents")
        ref_rotations = rotations.check_rotations(ref_rotations, "ref_rotations")
        if ref_rotations.ndim != 3:
            raise ValueError(f"`ref_rotations` must have shape (K, 3, 3), got {ref_rotations.shape}")
        validation.check_same_count(ref_latents, ref_rotations, "ref_latents", "ref_rotations")


def forward(net: EffGRot, variables: dict, ref_latents, ref_rotations, query_latents):
    """Training path for one object: (K,h,w,C), (K,3,3), (Q,h,w,C) -> raw 6D predictions (Q, 6)
    and retrieval scores (Q, K) (None without a retrieval head)."""
    _check_references(variables, ref_latents, ref_rotations)
    if _is_concrete(query_latents):
        _check_latents(variables, query_latents, "query_latents")
    return _forward(net, variables, ref_latents, ref_rotations, query_latents)


def forward_6d(net: EffGRot, variables: dict, ref_latents, ref_rotations, query_latents) -> jax.Array:
    """:func:`forward`'s raw 6D predictions (Q, 6) alone."""
    return forward(net, variables, ref_latents, ref_rotations, query_latents)[0]


def onboard(net: EffGRot, variables: dict, ref_latents, ref_rotations) -> References:
    """Embeds one object's references (K,h,w,C), (K,3,3) once; see :class:`References`."""
    _check_references(variables, ref_latents, ref_rotations)
    return _onboard(net, variables, ref_latents, ref_rotations)


def predict(
    net: EffGRot,
    variables: dict,
    references: References,
    query_latents,
    return_attention: bool = False,
    return_scores: bool = False,
):
    """Rotations (Q, 3, 3) of query latents (Q, h, w, C) given onboarded references.

    With ``return_attention``, also the last layer's attention of each query over the K references,
    averaged over heads and renormalised over the references (rows sum to 1): (Q, K). With
    ``return_scores`` (a net with a retrieval head), also the retrieval scores (Q, K). Extras follow
    the rotations in that order: ``R``, ``(R, attention)``, ``(R, scores)`` or ``(R, attention, scores)``.
    """
    if return_scores and not net.retrieval_dim:
        raise ValueError("predict: `return_scores` needs a net with a retrieval head (retrieval_dim > 0)")
    if _is_concrete(query_latents):
        _check_latents(variables, query_latents, "query_latents")
    return _predict(net, variables, references, query_latents, return_attention, return_scores)


# The public functions validate concrete input, then call these jitted cores (inlined when traced).
@functools.partial(jax.jit, static_argnums=0)
def _forward(net, variables, ref_latents, ref_rotations, query_latents):
    return net.apply(
        {"params": variables["params"]},
        _standardise(variables, ref_latents),
        jnp.asarray(ref_rotations, jnp.float32),
        _standardise(variables, query_latents),
    )


@functools.partial(jax.jit, static_argnums=0)
def _onboard(net, variables, ref_latents, ref_rotations):
    params = {"params": variables["params"]}
    tokens = net.apply(
        params,
        _standardise(variables, ref_latents),
        jnp.asarray(ref_rotations, jnp.float32),
        method=EffGRot.embed_references,
    )
    if net.attention == "full":
        return References(tokens=tokens, keys=None, values=None)
    keys, values, retrieval = net.apply(params, tokens, method=EffGRot.reference_keys_values)
    return References(tokens=tokens, keys=keys, values=values, retrieval=retrieval)


@functools.partial(jax.jit, static_argnums=(0, 4, 5))
def _predict(net, variables, references, query_latents, return_attention, return_scores):
    params = {"params": variables["params"]}
    queries = _standardise(variables, query_latents)
    if net.attention == "full":
        pred6d, weights = net.apply(params, references.tokens, queries, method=EffGRot.predict_full)
        scores = None
    else:
        pred6d, weights, scores = net.apply(
            params, queries, references.keys, references.values, references.retrieval, method=EffGRot.predict_isolated
        )
    out = (rotations.rot6d_to_matrix(pred6d),)
    if return_attention:
        over_refs = jnp.mean(weights[..., : references.tokens.shape[0]], axis=1)
        out += (over_refs / jnp.sum(over_refs, axis=-1, keepdims=True),)
    if return_scores:
        out += (scores,)
    return out if len(out) > 1 else out[0]


def merge_params(fresh: dict, trained: dict) -> dict:
    """``fresh`` parameters with every leaf of ``trained`` put in its place; leaves only ``fresh``
    has (a stem added to a trained net) keep their initialisation. Raises ValueError where
    ``trained`` has a leaf ``fresh`` lacks or one of another shape."""
    flat_fresh, flat_trained = traverse_util.flatten_dict(fresh), traverse_util.flatten_dict(trained)
    for path, leaf in flat_trained.items():
        if path not in flat_fresh or flat_fresh[path].shape != leaf.shape:
            found = "missing" if path not in flat_fresh else flat_fresh[path].shape
            raise ValueError(f"trained parameter {'/'.join(path)} {leaf.shape} does not fit the net ({found})")
    return traverse_util.unflatten_dict({**flat_fresh, **{k: jnp.asarray(v) for k, v in flat_trained.items()}})


def parameter_count(params) -> int:
    """Number of scalars in a parameter pytree (works on ``jax.eval_shape`` output)."""
    return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))
