"""Loading DINOv2 ViT checkpoints into the Eff-GRot transformer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import save_file

from effgrot_jax import dinov2, model


def _fake_dinov2(d, depth, mlp_hidden, seed=0, with_embeddings=True):
    """A state dict in the official DINOv2 key layout (torch Linear weights are (out, in))."""
    rng = np.random.default_rng(seed)
    r = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    state = {"norm.weight": r(d), "norm.bias": r(d)}
    if with_embeddings:
        state.update(
            {
                "patch_embed.proj.weight": r(d, 3, 14, 14),
                "patch_embed.proj.bias": r(d),
                "cls_token": r(1, 1, d),
                "pos_embed": r(1, 1370, d),
                "mask_token": r(1, d),
            }
        )
    for i in range(depth):
        b = f"blocks.{i}."
        state.update(
            {
                b + "norm1.weight": r(d),
                b + "norm1.bias": r(d),
                b + "attn.qkv.weight": r(3 * d, d),
                b + "attn.qkv.bias": r(3 * d),
                b + "attn.proj.weight": r(d, d),
                b + "attn.proj.bias": r(d),
                b + "ls1.gamma": r(d),
                b + "norm2.weight": r(d),
                b + "norm2.bias": r(d),
                b + "mlp.fc1.weight": r(mlp_hidden, d),
                b + "mlp.fc1.bias": r(mlp_hidden),
                b + "mlp.fc2.weight": r(d, mlp_hidden),
                b + "mlp.fc2.bias": r(d),
                b + "ls2.gamma": r(d),
            }
        )
    return state


def _assert_placed(state, params, depth):
    for i in range(depth):
        ours, b = params[f"blocks_{i}"], f"blocks.{i}."
        for name, leaf in [("norm1", "scale"), ("norm2", "scale")]:
            np.testing.assert_array_equal(ours[name][leaf], state[b + name + ".weight"])
            np.testing.assert_array_equal(ours[name]["bias"], state[b + name + ".bias"])
        for torch_name, our_name in [
            ("attn.qkv", "attn_qkv"),
            ("attn.proj", "attn_proj"),
            ("mlp.fc1", "mlp_fc1"),
            ("mlp.fc2", "mlp_fc2"),
        ]:
            np.testing.assert_array_equal(ours[our_name]["kernel"], state[b + torch_name + ".weight"].T)
            np.testing.assert_array_equal(ours[our_name]["bias"], state[b + torch_name + ".bias"])
        np.testing.assert_array_equal(ours["ls1"], state[b + "ls1.gamma"])
        np.testing.assert_array_equal(ours["ls2"], state[b + "ls2.gamma"])
    np.testing.assert_array_equal(params["norm"]["scale"], state["norm.weight"])
    np.testing.assert_array_equal(params["norm"]["bias"], state["norm.bias"])


def test_vit_s14_checkpoint_places_every_tensor(tmp_path):
    state = _fake_dinov2(384, 12, 1536)
    path = tmp_path / "dinov2_vits14.safetensors"
    save_file(state, str(path))
    net = model.EffGRot()  # ViT-S defaults
    variables = model.init_variables(net, jax.random.key(0), (8, 8, 32))
    loaded = dinov2.load_dinov2(path, variables)
    _assert_placed(state, loaded["params"], 12)
    # Parameters outside the transformer and the latent stats are untouched.
    for name in ("latent_proj", "rot_fc1", "rot_fc2", "head_fc1", "head_fc2", "mask_token"):
        jax.tree_util.tree_map(np.testing.assert_array_equal, loaded["params"][name], variables["params"][name])
    assert loaded["latent_stats"] is variables["latent_stats"]


def _layer_norm(x, w, b, eps=1e-6):
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def _gelu(x):
    from math import erf

    return 0.5 * x * (1 + np.vectorize(erf)(x / np.sqrt(2)))


def _dinov2_blocks_numpy(state, x, depth, heads):
    """DINOv2's Block.forward (torch semantics) for one sequence x (N, d), then the final norm."""
    n, d = x.shape
    for i in range(depth):
        p = lambda name, i=i: state[f"blocks.{i}.{name}"]  # noqa: E731
        h = _layer_norm(x, p("norm1.weight"), p("norm1.bias"))
        qkv = (h @ p("attn.qkv.weight").T + p("attn.qkv.bias")).reshape(n, 3, heads, d // heads).transpose(1, 2, 0, 3)
        q, k, v = qkv[0] * (d // heads) ** -0.5, qkv[1], qkv[2]
        logits = q @ k.transpose(0, 2, 1)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        attended = (w @ v).transpose(1, 0, 2).reshape(n, d)
        x = x + p("ls1.gamma") * (attended @ p("attn.proj.weight").T + p("attn.proj.bias"))
        h = _layer_norm(x, p("norm2.weight"), p("norm2.bias"))
        h = _gelu(h @ p("mlp.fc1.weight").T + p("mlp.fc1.bias")) @ p("mlp.fc2.weight").T + p("mlp.fc2.bias")
        x = x + p("ls2.gamma") * h
    return _layer_norm(x, state["norm.weight"], state["norm.bias"])


def test_loaded_blocks_compute_like_dinov2(tmp_path):
    state = {k: v * 0.3 for k, v in _fake_dinov2(32, 2, 128, seed=1, with_embeddings=False).items()}
    save_file(state, str(tmp_path / "tiny.safetensors"))
    net = model.EffGRot(embed_dim=32, depth=2, num_heads=4, attention="full")
    variables = dinov2.load_dinov2(
        tmp_path / "tiny.safetensors", model.init_variables(net, jax.random.key(0), (2, 2, 4))
    )
    tokens = np.random.default_rng(2).standard_normal((5, 32)).astype(np.float32)
    out, _ = net.apply({"params": variables["params"]}, jnp.asarray(tokens), 5, method=model.EffGRot.transform)
    out = net.apply({"params": variables["params"]}, out, method=lambda m, x: m.norm(x))
    np.testing.assert_allclose(np.asarray(out), _dinov2_blocks_numpy(state, tokens.astype(np.float64), 2, 4), atol=1e-4)


@pytest.fixture()
def tiny(tmp_path):
    net = model.EffGRot(embed_dim=32, depth=2, num_heads=4)
    return net, model.init_variables(net, jax.random.key(0), (2, 2, 4)), tmp_path


def _save(state, tmp_path, name="ckpt.safetensors"):
    save_file(state, str(tmp_path / name))
    return tmp_path / name


def test_shape_mismatch_raises(tiny):
    net, variables, tmp_path = tiny
    state = _fake_dinov2(32, 2, 128, with_embeddings=False)
    state["blocks.1.mlp.fc1.weight"] = np.zeros((64, 32), np.float32)
    with pytest.raises(ValueError, match=r"blocks\.1\.mlp\.fc1\.weight.*\(32, 64\).*\(32, 128\)"):
        dinov2.load_dinov2(_save(state, tmp_path), variables)
    with pytest.raises(ValueError, match="norm1.weight.*shape"):
        dinov2.load_dinov2(
            _save(_fake_dinov2(48, 2, 192, with_embeddings=False), tmp_path, "wide.safetensors"), variables
        )


def test_depth_missing_and_unexpected_keys(tiny):
    net, variables, tmp_path = tiny
    deeper = _fake_dinov2(32, 3, 128, with_embeddings=False)
    path = _save(deeper, tmp_path, "deep.safetensors")
    with pytest.raises(ValueError, match="depth 2.*3 blocks.*truncate=True"):
        dinov2.load_dinov2(path, variables)
    _assert_placed(deeper, dinov2.load_dinov2(path, variables, truncate=True)["params"], 2)
    with pytest.raises(ValueError, match="depth 2.*1 blocks"):
        dinov2.load_dinov2(
            _save(_fake_dinov2(32, 1, 128, with_embeddings=False), tmp_path, "shallow.safetensors"), variables
        )
    missing = _fake_dinov2(32, 2, 128, with_embeddings=False)
    del missing["blocks.0.ls2.gamma"]
    with pytest.raises(ValueError, match=r"missing `blocks\.0\.ls2\.gamma`"):
        dinov2.load_dinov2(_save(missing, tmp_path, "missing.safetensors"), variables)
    extra = {**_fake_dinov2(32, 2, 128, with_embeddings=False), "head.weight": np.zeros((3, 3), np.float32)}
    with pytest.raises(ValueError, match="outside the DINOv2 layout.*head.weight"):
        dinov2.load_dinov2(_save(extra, tmp_path, "extra.safetensors"), variables)
    with pytest.raises(ValueError, match="not a file"):
        dinov2.load_dinov2(tmp_path / "nope.pth", variables)


def test_torch_pth_checkpoint(tiny):
    torch = pytest.importorskip("torch")
    pytest.importorskip("effgrot_jax.state_dicts")
    net, variables, tmp_path = tiny
    state = _fake_dinov2(32, 2, 128)
    torch.save({k: torch.from_numpy(v).half() for k, v in state.items()}, tmp_path / "dinov2.pth")
    loaded = dinov2.load_dinov2(tmp_path / "dinov2.pth", variables)
    _assert_placed({k: v.astype(np.float16).astype(np.float32) for k, v in state.items()}, loaded["params"], 2)
