"""The PyTorch latency peer (experiments/torch_peer.py): a faithful Eff-GRot shape, test-only dependency."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
torch_peer = pytest.importorskip("experiments.torch_peer")


def test_peer_predicts_rotations_each_query_independently():
    torch.manual_seed(0)
    peer = torch_peer.PeerEffGRot(embed_dim=32, depth=1, num_heads=2).eval()
    images = torch.rand(3, 3, 64, 64) * 2 - 1
    with torch.inference_mode():
        peer.onboard(torch.rand(4, 3, 64, 64) * 2 - 1, torch.randn(4, 6))
        together, alone = peer(images), peer(images[1:2])
    R = together.numpy()
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(alone.numpy()[0], R[1], atol=1e-5)  # query isolation: no query sees another


def test_settings_give_float32_and_bf16_rows():
    rows = [row for row, _, _ in torch_peer.settings([2], [1])]
    assert [r["implementation"].split()[-1] for r in rows] == ["float32", "autocast"]
    assert all(r["refs"] == 2 and r["queries"] == 1 for r in rows)
