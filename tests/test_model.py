"""The Eff-GRot network: invariances, the cached prediction path, attention, jit/vmap, validation."""

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from effgrot_jax import model, rotations

LATENT_SHAPE = (2, 2, 4)
K, Q = 6, 4


def _net(**overrides):
    return model.EffGRot(**{"embed_dim": 32, "depth": 2, "num_heads": 4, **overrides})


def _variables(net):
    variables = model.init_variables(net, jax.random.key(0), LATENT_SHAPE)
    key_mean, key_std = jax.random.split(jax.random.key(1))
    variables["latent_stats"] = {
        "mean": jax.random.normal(key_mean, (LATENT_SHAPE[-1],)),
        "std": jnp.exp(jax.random.normal(key_std, (LATENT_SHAPE[-1],))),
    }
    return variables


def _object(seed, k=K, q=Q):
    keys = jax.random.split(jax.random.key(seed), 3)
    return (
        jax.random.normal(keys[0], (k,) + LATENT_SHAPE),
        rotations.random_rotations(keys[1], (k,)),
        jax.random.normal(keys[2], (q,) + LATENT_SHAPE),
    )


@pytest.fixture(scope="module")
def setup():
    net = _net()
    return net, _variables(net)


def test_forward_shapes_and_cached_path_matches(setup):
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(2)
    pred6d = model.forward_6d(net, variables, ref_latents, ref_R, query_latents)
    chex.assert_shape(pred6d, (Q, 6))
    chex.assert_tree_all_finite(pred6d)
    refs = model.onboard(net, variables, ref_latents, ref_R)
    chex.assert_shape(refs.tokens, (K, 32))
    chex.assert_shape([refs.keys, refs.values], (2, K, 4, 8))
    R = model.predict(net, variables, refs, query_latents)
    chex.assert_trees_all_close(R, rotations.rot6d_to_matrix(pred6d), atol=1e-5)
    chex.assert_trees_all_close(jnp.linalg.det(R), jnp.ones(Q), atol=1e-5)


def test_reference_permutation_invariance(setup):
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(3)
    perm = np.array([3, 0, 5, 1, 4, 2])
    base = model.forward_6d(net, variables, ref_latents, ref_R, query_latents)
    permuted = model.forward_6d(net, variables, ref_latents[perm], ref_R[perm], query_latents)
    chex.assert_trees_all_close(base, permuted, atol=1e-5)
    R = model.predict(net, variables, model.onboard(net, variables, ref_latents[perm], ref_R[perm]), query_latents)
    chex.assert_trees_all_close(R, rotations.rot6d_to_matrix(base), atol=1e-5)


def test_query_isolation(setup):
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(4)
    together = model.forward_6d(net, variables, ref_latents, ref_R, query_latents)
    alone = model.forward_6d(net, variables, ref_latents, ref_R, query_latents[2:3])
    chex.assert_trees_all_close(alone[0], together[2], atol=1e-5)
    refs = model.onboard(net, variables, ref_latents, ref_R)
    chex.assert_trees_all_close(
        model.predict(net, variables, refs, query_latents[1:3]),
        model.predict(net, variables, refs, query_latents)[1:3],
        atol=1e-5,
    )


def test_full_attention_differs_and_falls_back(setup):
    _, variables = setup  # same parameter tree: only the mask changes
    net_full = _net(attention="full")
    ref_latents, ref_R, query_latents = _object(5)
    isolated = model.forward_6d(_net(), variables, ref_latents, ref_R, query_latents)
    full = model.forward_6d(net_full, variables, ref_latents, ref_R, query_latents)
    assert float(jnp.abs(full - isolated).max()) > 1e-3
    # Under full attention a query depends on the other queries.
    alone = model.forward_6d(net_full, variables, ref_latents, ref_R, query_latents[:1])
    assert float(jnp.abs(alone[0] - full[0]).max()) > 1e-4
    refs = model.onboard(net_full, variables, ref_latents, ref_R)
    assert refs.keys is None and refs.values is None
    chex.assert_trees_all_close(
        model.predict(net_full, variables, refs, query_latents), rotations.rot6d_to_matrix(full), atol=1e-5
    )


@pytest.mark.parametrize("attention", model.ATTENTION_MODES)
def test_attention_output(setup, attention):
    net, variables = _net(attention=attention), setup[1]
    ref_latents, ref_R, query_latents = _object(6)
    refs = model.onboard(net, variables, ref_latents, ref_R)
    R, attn = model.predict(net, variables, refs, query_latents, return_attention=True)
    chex.assert_shape(R, (Q, 3, 3))
    chex.assert_shape(attn, (Q, K))
    assert float(attn.min()) >= 0.0
    chex.assert_trees_all_close(attn.sum(-1), jnp.ones(Q), atol=1e-5)
    assert float(jnp.abs(attn - 1.0 / K).max()) > 1e-4  # not trivially uniform
    chex.assert_trees_all_close(R, model.predict(net, variables, refs, query_latents), atol=1e-6)


def test_retrieval_head_scores_agree_between_training_and_cached_paths():
    net = _net(retrieval_dim=8)
    variables = _variables(net)
    ref_latents, ref_R, query_latents = _object(7)
    pred6d, scores = model.forward(net, variables, ref_latents, ref_R, query_latents)
    chex.assert_shape([pred6d, scores], [(Q, 6), (Q, K)])
    refs = model.onboard(net, variables, ref_latents, ref_R)
    chex.assert_shape(refs.retrieval, (K, 8))
    chex.assert_trees_all_close(jnp.linalg.norm(refs.retrieval, axis=-1), jnp.ones(K), atol=1e-5)
    R, cached_scores = model.predict(net, variables, refs, query_latents, return_scores=True)
    chex.assert_trees_all_close(cached_scores, scores, atol=1e-4)
    chex.assert_trees_all_close(R, rotations.rot6d_to_matrix(pred6d), atol=1e-5)
    assert float(jnp.abs(scores).max()) <= 10.0 + 1e-4  # cosines times the initial scale 10
    assert float(scores.std()) > 1e-3
    perm = jnp.array([3, 0, 5, 1, 4, 2])
    _, permuted = model.forward(net, variables, ref_latents[perm], ref_R[perm], query_latents)
    chex.assert_trees_all_close(permuted, scores[:, perm], atol=1e-4)
    # The regression path is the net's without the head: the head adds parameters, changes nothing else.
    plain = _net()
    trained = {**variables, "params": {k: v for k, v in variables["params"].items() if not k.startswith("retrieval")}}
    chex.assert_trees_all_close(model.forward_6d(plain, trained, ref_latents, ref_R, query_latents), pred6d, atol=1e-6)
    assert model.forward(plain, trained, ref_latents, ref_R, query_latents)[1] is None


def test_retrieval_head_needs_query_isolation_and_scores_need_the_head(setup):
    with pytest.raises(ValueError, match="retrieval head.*query_isolation"):
        _net(retrieval_dim=8, attention="full")
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(8)
    refs = model.onboard(net, variables, ref_latents, ref_R)
    assert refs.retrieval is None
    with pytest.raises(ValueError, match="return_scores.*retrieval head"):
        model.predict(net, variables, refs, query_latents, return_scores=True)


@pytest.mark.parametrize("attention", model.ATTENTION_MODES)
def test_jit_vmap_over_objects(setup, attention):
    net, variables = _net(attention=attention), setup[1]
    objects = [_object(10 + i) for i in range(3)]
    ref_latents, ref_R, query_latents = (jnp.stack(x) for x in zip(*objects))
    over_objects = lambda f: jax.jit(jax.vmap(f, in_axes=(None, 0, 0, 0)))  # noqa: E731
    pred6d = over_objects(lambda v, a, b, c: model.forward_6d(net, v, a, b, c))(
        variables, ref_latents, ref_R, query_latents
    )
    refs = jax.jit(jax.vmap(lambda v, a, b: model.onboard(net, v, a, b), in_axes=(None, 0, 0)))(
        variables, ref_latents, ref_R
    )
    R, attn = jax.jit(
        jax.vmap(lambda v, r, q: model.predict(net, v, r, q, return_attention=True), in_axes=(None, 0, 0))
    )(variables, refs, query_latents)
    chex.assert_shape([pred6d, R, attn], [(3, Q, 6), (3, Q, 3, 3), (3, Q, K)])
    for i, (a, b, c) in enumerate(objects):
        chex.assert_trees_all_close(pred6d[i], model.forward_6d(net, variables, a, b, c), atol=1e-5)
    chex.assert_trees_all_close(R, rotations.rot6d_to_matrix(pred6d), atol=1e-5)


def test_gradients_reach_params_only(setup):
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(7)
    target = rotations.matrix_to_rot6d(rotations.random_rotations(jax.random.key(8), (Q,)))

    def loss(params):
        v = {"params": params, "latent_stats": variables["latent_stats"]}
        return jnp.sum((model.forward_6d(net, v, ref_latents, ref_R, query_latents) - target) ** 2)

    grads = jax.jit(jax.grad(loss))(variables["params"])
    chex.assert_trees_all_equal_shapes(grads, variables["params"])
    chex.assert_tree_all_finite(grads)
    assert float(jnp.abs(grads["rot_fc1"]["kernel"]).max()) > 0
    assert float(jnp.abs(grads["mask_token"]).max()) > 0


def test_latent_stats_standardise(setup):
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(9)
    stats = variables["latent_stats"]
    unit = {"params": variables["params"], "latent_stats": {"mean": jnp.zeros(4), "std": jnp.ones(4)}}
    standardise = lambda x: (x - stats["mean"]) / stats["std"]  # noqa: E731
    chex.assert_trees_all_close(
        model.forward_6d(net, variables, ref_latents, ref_R, query_latents),
        model.forward_6d(net, unit, standardise(ref_latents), ref_R, standardise(query_latents)),
        atol=1e-5,
    )


def test_bfloat16_compute_is_close(setup):
    _, variables = setup
    ref_latents, ref_R, query_latents = _object(11)
    f32 = model.forward_6d(_net(), variables, ref_latents, ref_R, query_latents)
    bf16 = model.forward_6d(_net(dtype="bfloat16"), variables, ref_latents, ref_R, query_latents)
    assert bf16.dtype == jnp.float32
    chex.assert_trees_all_close(bf16, f32, atol=0.1)


def test_bad_inputs_raise(setup):
    net, variables = setup
    ref_latents, ref_R, query_latents = _object(12)
    refs = model.onboard(net, variables, ref_latents, ref_R)
    nan_latents = ref_latents.at[0, 0, 0, 0].set(jnp.nan)
    bad_cases = [
        ((ref_latents[0], ref_R), "ref_latents.*rank 4"),
        ((ref_latents[..., :3], ref_R), "ref_latents.*latent shape"),
        ((ref_latents, ref_R * 1.1), "ref_rotations.*not rotations"),
        ((ref_latents, -ref_R), "ref_rotations.*reflections"),
        ((ref_latents, ref_R.at[0, 0, 0].set(jnp.nan)), "ref_rotations.*NaN"),
        ((ref_latents[:0], ref_R[:0]), "ref_latents.*empty"),
        ((ref_latents, ref_R[:-1]), "same count"),
        ((nan_latents, ref_R), "ref_latents.*NaN"),
    ]
    for args, message in bad_cases:
        with pytest.raises(ValueError, match=message):
            model.onboard(net, variables, *args)
        with pytest.raises(ValueError, match=message):
            model.forward_6d(net, variables, *args, query_latents)
    with pytest.raises(ValueError, match="query_latents.*latent shape"):
        model.predict(net, variables, refs, jnp.zeros((2, 4, 4, 4)))
    with pytest.raises(ValueError, match="query_latents.*empty"):
        model.predict(net, variables, refs, query_latents[:0])
    with pytest.raises(ValueError, match="query_latents.*NaN"):
        model.forward_6d(net, variables, ref_latents, ref_R, nan_latents)


def test_net_from_config_and_field_checks():
    config = ml_collections.ConfigDict(
        dict(embed_dim=32, depth=2, num_heads=4, mlp_ratio=2.0, layerscale_init=1e-5, attention="full", dtype="float32")
    )
    net = model.net_from_config(config)
    assert (net.embed_dim, net.depth, net.num_heads, net.mlp_ratio, net.attention) == (32, 2, 4, 2.0, "full")
    assert model.EffGRot(**model.net_fields(net)) == net
    variables = model.init_variables(net, jax.random.key(0), LATENT_SHAPE)
    chex.assert_trees_all_close(variables["params"]["blocks_1"]["ls2"], jnp.full((32,), 1e-5))
    chex.assert_shape(variables["params"]["blocks_0"]["mlp_fc1"]["kernel"], (32, 64))
    with pytest.raises(ValueError, match="unknown keys.*embed_dims"):
        model.net_from_config(ml_collections.ConfigDict(dict(embed_dims=32)))
    with pytest.raises(ValueError, match="divisible"):
        model.EffGRot(embed_dim=30, num_heads=4)
    with pytest.raises(ValueError, match="attention"):
        model.EffGRot(attention="causal")


def test_vit_s_parameter_count():
    """Hand count for ViT-S (d=384, 12 blocks, MLP 1536), per block:
    norm1 768 + qkv 384*1152+1152 = 443,520 + proj 147,840 + ls1 384 + norm2 768
    + fc1 384*1536+1536 = 591,360 + fc2 1536*384+384 = 590,208 + ls2 384 = 1,775,232.
    12 blocks + final norm 768 = 21,303,552 (DINOv2 ViT-S/14's blocks + norm).
    Rest for 8x8x32 latents: latent_proj 2048*384+384 = 786,816; MLP_rot 6*384+384 + 384*384+384
    = 150,528; mask 384; head 384*384+384 + 384*6+6 = 150,150. Total 22,391,430.
    """
    net = model.EffGRot()
    assert (net.embed_dim, net.depth, net.num_heads, net.mlp_ratio) == (384, 12, 6, 4.0)
    shapes = jax.eval_shape(lambda key: model.init_variables(net, key, (8, 8, 32)), jax.random.key(0))["params"]
    transformer = {k: v for k, v in shapes.items() if k.startswith("blocks_") or k == "norm"}
    assert model.parameter_count(shapes["blocks_0"]) == 1_775_232
    assert model.parameter_count(transformer) == 21_303_552
    assert model.parameter_count(shapes) == 22_391_430


def test_stem_starts_as_the_identity_then_learns():
    """A stem added to a trained net computes what the net computed, and gradients reach the stem."""
    plain, stemmed = _net(), _net(stem_width=8)
    trained = _variables(plain)
    variables = {**trained, "params": model.merge_params(_variables(stemmed)["params"], trained["params"])}
    ref_latents, ref_R, query_latents = _object(5)
    chex.assert_trees_all_close(
        model.forward_6d(stemmed, variables, ref_latents, ref_R, query_latents),
        model.forward_6d(plain, trained, ref_latents, ref_R, query_latents),
        atol=1e-6,
    )
    refs = model.onboard(stemmed, variables, ref_latents, ref_R)
    chex.assert_trees_all_close(
        model.predict(stemmed, variables, refs, query_latents),
        rotations.rot6d_to_matrix(model.forward_6d(stemmed, variables, ref_latents, ref_R, query_latents)),
        atol=1e-5,
    )

    def loss(params):
        return jnp.sum(model.forward_6d(stemmed, {**variables, "params": params}, ref_latents, ref_R, query_latents))

    grads = jax.grad(loss)(variables["params"])
    assert float(jnp.max(jnp.abs(grads["stem"]["modulation"]["kernel"]))) > 0


def test_merge_params_refuses_parameters_that_do_not_fit():
    small, wide = _variables(_net())["params"], _variables(_net(embed_dim=64))["params"]
    with pytest.raises(ValueError, match="does not fit"):
        model.merge_params(wide, small)
    with pytest.raises(ValueError, match="stem_width"):
        model.EffGRot(stem_width=-1)
