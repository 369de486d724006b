"""Encoders: parameter counts, parity with diffusers/PyTorch on random weights, real TAEF2 weights, weight lookup."""

import os
from pathlib import Path

import chex
import cv2
import jax
import numpy as np
import pytest

from effgrot_jax import encoders
from effgrot_jax.encoders import taesd, weights

REAL_WEIGHTS_DIR = Path(
    os.environ.get("EFFGROT_WEIGHTS_DIR") or Path(__file__).resolve().parents[1] / ".." / "shared" / "weights"
)
PARITY_TOL = 1e-4


def _images(batch=2, size=64, seed=0):
    return np.random.default_rng(seed).uniform(size=(batch, size, size, 3)).astype(np.float32)


def _count(params, prefix=""):
    return sum(v.size for k, v in params.items() if k.startswith(prefix))


def test_parameter_counts_match_published_models():
    assert _count(encoders.random_encoder("taesd", 0).params) == 1_222_532
    assert _count(encoders.random_encoder("taef2", 0).params) == 1_338_528
    sd = encoders.random_encoder("sdvae", 0).params
    assert _count(sd, "encoder.") == 34_163_592
    assert _count(sd, "quant_conv.") == 72


@pytest.mark.parametrize("name, channels", [("taesd", 4), ("taesd3", 16), ("taef2", 32)])
def test_random_encoder_shapes_and_determinism(name, channels):
    enc = encoders.random_encoder(name, jax.random.key(3))
    latents = encoders.encode(enc, _images(batch=3, size=32))
    chex.assert_shape(latents, (3, 4, 4, channels))
    chex.assert_tree_all_finite(latents)
    assert enc.latent_channels == channels
    again = encoders.random_encoder(name, jax.random.key(3))
    assert again.fingerprint == enc.fingerprint and again.fingerprint.startswith(f"{name}-random-")
    np.testing.assert_array_equal(encoders.encode(again, _images(batch=3, size=32)), latents)
    other = encoders.random_encoder(name, jax.random.key(4))
    assert other.fingerprint != enc.fingerprint
    assert not np.allclose(encoders.encode(other, _images(batch=3, size=32)), latents)


@pytest.mark.parametrize("name", ["taesd", "sdvae"])
def test_batches_encoded_in_chunks_match_single_images(name):
    enc = encoders.random_encoder(name, 1)
    images = _images(batch=10, size=16)  # chunks of 2, run sequentially
    singles = np.concatenate([encoders.encode(enc, image[None]) for image in images])
    np.testing.assert_allclose(encoders.encode(enc, images), singles, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(encoders.encode(enc, images, batch_size=3), singles, atol=1e-5, rtol=1e-5)


def test_encode_rejects_bad_images():
    enc = encoders.random_encoder("taesd", 0)
    with pytest.raises(ValueError, match="rank 4"):
        encoders.encode(enc, np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        encoders.encode(enc, np.full((1, 64, 64, 3), 2.0, np.float32))
    with pytest.raises(ValueError, match="multiples of 8"):
        encoders.encode(enc, np.zeros((1, 60, 64, 3), np.float32))
    with pytest.raises(ValueError, match="`name`"):
        encoders.random_encoder("vqgan", 0)


# ---------------------------------------------------------------- parity with PyTorch (test-only extra)


def _randomise_norms(module, torch, seed=0):
    """Non-trivial GroupNorm affine params, so a mix-up of scale and shift cannot pass unnoticed."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for sub in module.modules():
            if isinstance(sub, torch.nn.GroupNorm):
                sub.weight.copy_(1 + 0.2 * torch.randn(sub.weight.shape, generator=gen))
                sub.bias.copy_(0.2 * torch.randn(sub.bias.shape, generator=gen))


def _tiny_autoencoder(torch, latent_channels):
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(latent_channels)
    return diffusers.AutoencoderTiny(latent_channels=latent_channels).eval()


def _torch_latents(torch, encoder_fn, images):
    with torch.no_grad():
        out = encoder_fn(torch.from_numpy(images).permute(0, 3, 1, 2))
    return out.permute(0, 2, 3, 1).numpy()


def test_taesd_matches_diffusers_autoencoder_tiny_safetensors(tmp_path):
    torch = pytest.importorskip("torch")
    model = _tiny_autoencoder(torch, 4)
    model.save_pretrained(tmp_path)
    enc = encoders.load_encoder("taesd", tmp_path / "diffusion_pytorch_model.safetensors")
    images = _images()
    expected = _torch_latents(torch, lambda x: model.encoder(2 * x - 1), images)  # diffusers takes [-1, 1]
    got = encoders.encode(enc, images)
    chex.assert_shape(got, (2, 8, 8, 4))
    assert np.abs(expected).max() > 1e-2
    np.testing.assert_allclose(got, expected, atol=PARITY_TOL, rtol=0)


def test_taesd3_matches_diffusers_from_original_fp16_pth(tmp_path):
    """The published `.pth` layout (`N.*`, float16) of a 16-channel encoder, written with torch.save."""
    torch = pytest.importorskip("torch")
    model = _tiny_autoencoder(torch, 16).half().float()  # weights exactly representable in fp16
    prefix = "encoder.layers."
    state = {k[len(prefix) :]: v.half() for k, v in model.state_dict().items() if k.startswith(prefix)}
    torch.save(state, tmp_path / "taesd3_encoder.pth")
    enc = encoders.load_encoder("taesd3", tmp_path / "taesd3_encoder.pth")
    images = _images()
    expected = _torch_latents(torch, lambda x: model.encoder(2 * x - 1), images)
    np.testing.assert_allclose(encoders.encode(enc, images), expected, atol=PARITY_TOL, rtol=0)


def _torch_taesd_encoder(torch, latent_channels, pool):
    """The original TAESD encoder (`nn.Sequential`), with the TAEF2 group-norm pool branch in Blocks 11-13."""
    nn = torch.nn

    class Block(nn.Module):
        def __init__(self, with_pool):
            super().__init__()
            self.conv = nn.Sequential(
                nn.Conv2d(64, 64, 3, padding=1),
                nn.ReLU(),
                nn.Conv2d(64, 64, 3, padding=1),
                nn.ReLU(),
                nn.Conv2d(64, 64, 3, padding=1),
            )
            self.pool = (
                nn.Sequential(
                    nn.Conv2d(64, 256, 1, bias=False),
                    nn.GroupNorm(4, 256),
                    nn.ReLU(),
                    nn.Conv2d(256, 64, 1, bias=False),
                )
                if with_pool
                else None
            )

        def forward(self, x):
            if self.pool is not None:
                x = x + self.pool(x)
            return torch.relu(self.conv(x) + x)

    down = lambda: nn.Conv2d(64, 64, 3, padding=1, stride=2, bias=False)  # noqa: E731
    return nn.Sequential(
        nn.Conv2d(3, 64, 3, padding=1),
        Block(False),
        down(),
        Block(False),
        Block(False),
        Block(False),
        down(),
        Block(False),
        Block(False),
        Block(False),
        down(),
        Block(pool),
        Block(pool),
        Block(pool),
        nn.Conv2d(64, latent_channels, 3, padding=1),
    ).eval()


def test_taef2_pool_branch_matches_torch_reference(tmp_path):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = _torch_taesd_encoder(torch, 32, pool=True)
    _randomise_norms(model, torch)
    torch.save(model.state_dict(), tmp_path / "taef2_encoder.pth")
    enc = encoders.load_encoder("taef2", tmp_path / "taef2_encoder.pth")
    images = _images()
    np.testing.assert_allclose(
        encoders.encode(enc, images), _torch_latents(torch, model, images), atol=PARITY_TOL, rtol=0
    )


@pytest.fixture(scope="module")
def sd15_vae():
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    model = diffusers.AutoencoderKL(
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(128, 256, 512, 512),
        layers_per_block=2,
        latent_channels=4,
        norm_num_groups=32,
    ).eval()
    _randomise_norms(model.encoder, torch)
    return torch, model


def test_sdvae_matches_diffusers_autoencoder_kl(tmp_path, sd15_vae):
    torch, model = sd15_vae
    model.save_pretrained(tmp_path)
    enc = encoders.load_encoder("sdvae", tmp_path / "diffusion_pytorch_model.safetensors")
    images = _images(batch=1)
    expected = _torch_latents(torch, lambda x: model.encode(2 * x - 1).latent_dist.mean * 0.18215, images)
    got = encoders.encode(enc, images)
    chex.assert_shape(got, (1, 8, 8, 4))
    assert np.abs(expected).max() > 1e-2
    np.testing.assert_allclose(got, expected, atol=PARITY_TOL, rtol=0)


def test_sdvae_accepts_old_attention_key_names(tmp_path, sd15_vae):
    from safetensors.numpy import save_file

    torch, model = sd15_vae
    new_names = {"to_q": "query", "to_k": "key", "to_v": "value", "to_out.0": "proj_attn"}
    state = {}
    for key, value in model.state_dict().items():
        for new, old in new_names.items():
            key = key.replace(f"attentions.0.{new}.", f"attentions.0.{old}.")
        state[key] = value.numpy()
    assert "encoder.mid_block.attentions.0.proj_attn.weight" in state
    save_file(state, str(tmp_path / "old.safetensors"))
    old = encoders.load_encoder("sdvae", tmp_path / "old.safetensors").params
    model.save_pretrained(tmp_path)
    new = encoders.load_encoder("sdvae", tmp_path / "diffusion_pytorch_model.safetensors").params
    assert set(old) == set(new)
    for key in new:
        np.testing.assert_array_equal(old[key], new[key], err_msg=key)


# ---------------------------------------------------------------- loading errors


def test_wrong_file_for_name_and_broken_layout_are_clear_errors(tmp_path):
    torch = pytest.importorskip("torch")
    state = {
        k: torch.tensor(v)
        for k, v in encoders.layers.random_state_dict(jax.random.key(0), taesd.param_shapes(32, True)).items()
    }
    torch.save(state, tmp_path / "f2.pth")
    with pytest.raises(ValueError, match="32 latent channels"):
        encoders.load_encoder("taesd", tmp_path / "f2.pth")
    del state["5.conv.2.weight"]
    torch.save(state, tmp_path / "broken.pth")
    with pytest.raises(ValueError, match=r"missing \['5.conv.2.weight'\]"):
        encoders.load_encoder("taef2", tmp_path / "broken.pth")
    (tmp_path / "junk.bin").write_bytes(b"not weights")
    with pytest.raises(ValueError, match="neither a torch.save zip nor a safetensors"):
        encoders.load_encoder("taef2", tmp_path / "junk.bin")


# ---------------------------------------------------------------- real TAEF2 weights


@pytest.fixture(scope="module")
def real_taef2():
    path = REAL_WEIGHTS_DIR / "taef2_encoder.pth"
    if not path.is_file():
        pytest.skip(
            f"real TAEF2 weights absent: no {path} (set EFFGROT_WEIGHTS_DIR to the folder holding taef2_encoder.pth)"
        )
    return path, encoders.load_encoder("taef2", path)


def test_real_taef2_loads_and_encodes(real_taef2):
    path, enc = real_taef2
    assert enc.fingerprint == "taef2-10a4e1021e89"  # sha256 in the weights README
    latents = encoders.encode(enc, _images(batch=1))
    chex.assert_shape(latents, (1, 8, 8, 32))
    chex.assert_tree_all_finite(latents)


def test_real_taef2_matches_torch_reference(real_taef2):
    torch = pytest.importorskip("torch")
    path, enc = real_taef2
    model = _torch_taesd_encoder(torch, 32, pool=True)
    model.load_state_dict({k: v.float() for k, v in torch.load(path).items()})
    images = _images()
    np.testing.assert_allclose(
        encoders.encode(enc, images), _torch_latents(torch, model, images), atol=PARITY_TOL, rtol=0
    )


def _drawn_image(size=64):
    image = np.full((size, size, 3), 235, np.uint8)
    cv2.rectangle(image, (4, 6), (26, 30), (200, 30, 30), -1)
    cv2.circle(image, (46, 18), 11, (30, 160, 40), -1)
    cv2.fillPoly(image, [np.array([[8, 60], [30, 38], [34, 60]], np.int32)], (20, 40, 190))
    cv2.putText(image, "Fx", (36, 58), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (10, 10, 10), 2)
    return image


def test_real_taef2_latent_of_drawn_image_is_not_degenerate(real_taef2):
    _, enc = real_taef2
    image = _drawn_image()
    latents = encoders.encode(enc, np.stack([image, image[:, ::-1]]))
    relative_difference = np.linalg.norm(latents[0] - latents[1]) / np.linalg.norm(latents[0])
    assert relative_difference > 0.3
    assert latents[0].std(axis=(0, 1)).mean() > 0.05  # varies over space, not a constant map


# ---------------------------------------------------------------- weight lookup


@pytest.fixture
def lookup_env(tmp_path, monkeypatch):
    env_dir, cache_root = tmp_path / "env", tmp_path / "xdg"
    env_dir.mkdir()
    monkeypatch.setenv("EFFGROT_WEIGHTS_DIR", str(env_dir))
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache_root))
    downloads = []

    def fake_download(url, dest):
        downloads.append((url, dest))
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(b"downloaded")

    monkeypatch.setattr(weights, "download", fake_download)
    return env_dir, cache_root / "effgrot_jax", downloads


def test_resolve_weights_lookup_order(tmp_path, lookup_env):
    env_dir, cache, downloads = lookup_env
    explicit = tmp_path / "mine.pth"
    explicit.write_bytes(b"x")
    assert encoders.resolve_weights("taef2", explicit) == explicit

    path = encoders.resolve_weights("taef2")  # nothing local: downloaded into the cache
    assert path == cache / "taef2_encoder.pth" and path.read_bytes() == b"downloaded"
    assert downloads == [("https://github.com/madebyollin/taesd/raw/main/taef2_encoder.pth", path)]

    assert encoders.resolve_weights("taef2") == path and len(downloads) == 1  # cached now
    (env_dir / "taef2_encoder.pth").write_bytes(b"env")
    assert encoders.resolve_weights("taef2") == env_dir / "taef2_encoder.pth"  # env dir before the cache

    encoders.resolve_weights("sdvae")
    assert downloads[-1][0].startswith("https://huggingface.co/stable-diffusion-v1-5/stable-diffusion-v1-5/")


def test_resolve_weights_offline_error_names_file_source_and_destination(tmp_path, lookup_env, monkeypatch):
    _, cache, _ = lookup_env
    attempts = []

    def offline(url, dest):
        attempts.append(url)
        raise OSError("network unreachable")

    monkeypatch.setattr(weights, "download", offline)
    with pytest.raises(encoders.WeightsNotFoundError) as info:
        encoders.resolve_weights("taesd")
    message = str(info.value)
    assert isinstance(info.value, FileNotFoundError)
    for needle in (
        "taesd_encoder.pth",
        "https://github.com/madebyollin/taesd/raw/main/taesd_encoder.pth",
        str(cache),
        "EFFGROT_WEIGHTS_DIR",
        "network unreachable",
    ):
        assert needle in message
    with pytest.raises(encoders.WeightsNotFoundError, match="taesd_encoder.pth"):
        encoders.resolve_weights("taesd", download_missing=False)
    assert len(attempts) == 1  # only the first call tried to download
    with pytest.raises(encoders.WeightsNotFoundError, match="does not exist"):
        encoders.resolve_weights("taesd", tmp_path / "nope.pth")
    with pytest.raises(ValueError, match="`name`"):
        encoders.resolve_weights("taesd9")


def test_download_is_atomic(tmp_path, monkeypatch):
    dest = tmp_path / "cache" / "w.pth"

    class Broken:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def read(self, n):
            raise OSError("connection reset")

    monkeypatch.setattr(weights.urllib.request, "urlopen", lambda url, timeout: Broken())
    with pytest.raises(OSError, match="connection reset"):
        weights.download("https://example.invalid/w.pth", dest)
    assert list(dest.parent.iterdir()) == []  # no partial file left behind
