"""The plain PyTorch Eff-GRot a user would write: the latency peer of ``effgrot_jax.benchmark``.

    python experiments/torch_peer.py --refs 64 --queries 1,30 [--json]

diffusers ``AutoencoderTiny`` (TAESD layout, random weights) encodes the 64x64 query crops; a
ViT-S-size ``nn.TransformerEncoder`` (12 pre-LN layers, d=384, 6 heads, MLP 1536, exact GELU) runs
over the reference tokens (encoded and embedded beforehand) and the query tokens with the
query-isolation mask, recomputing the references every call (no K/V cache, as a plain PyTorch
model does); a LayerNorm + two-layer head gives 6D, then Gram-Schmidt. 2 threads. Rows: float32,
and the same under ``torch.autocast("cpu", dtype=torch.bfloat16)``. ``python -m effgrot_jax.benchmark``
times these rows interleaved with its own; this script times the peer alone the same way.

Test-only dependency (``pip install .[parity]``): the package never imports torch.
"""

from __future__ import annotations

import argparse
import contextlib
import json

import torch
from diffusers import AutoencoderTiny
from torch import nn

CROP = 64
THREADS = 2
DTYPES = ("float32", "bfloat16")  # bfloat16: float32 weights under torch.autocast("cpu", torch.bfloat16)


class PeerEffGRot(nn.Module):
    """Encoder + ViT-S-size transformer; ``forward(query_images (Q,3,64,64) in [-1, 1]) -> (Q, 3, 3)``."""

    def __init__(self, latent_channels: int = 4, embed_dim: int = 384, depth: int = 12, num_heads: int = 6):
        super().__init__()
        self.encoder = AutoencoderTiny(latent_channels=latent_channels).encoder
        self.latent_proj = nn.Linear(latent_channels * (CROP // 8) ** 2, embed_dim)
        self.rotation_mlp = nn.Sequential(nn.Linear(6, embed_dim), nn.GELU(), nn.Linear(embed_dim, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(embed_dim))
        layer = nn.TransformerEncoderLayer(
            embed_dim,
            num_heads,
            4 * embed_dim,
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
            layer_norm_eps=1e-6,
        )
        self.transformer = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.head = nn.Sequential(
            nn.LayerNorm(embed_dim, eps=1e-6), nn.Linear(embed_dim, embed_dim), nn.GELU(), nn.Linear(embed_dim, 6)
        )
        self.register_buffer("ref_tokens", torch.zeros(0, embed_dim), persistent=False)

    def tokens(self, images: torch.Tensor) -> torch.Tensor:
        return self.latent_proj(self.encoder(images).flatten(1))

    def onboard(self, images: torch.Tensor, rot6d: torch.Tensor) -> None:
        """Reference images (K,3,64,64) in [-1, 1] and their 6D rotations (K, 6), once."""
        self.ref_tokens = self.tokens(images) + self.rotation_mlp(rot6d)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        queries = self.tokens(images) + self.mask_token
        k, n = self.ref_tokens.shape[0], self.ref_tokens.shape[0] + queries.shape[0]
        col = torch.arange(n)
        blocked = ~((col[None, :] < k) | (col[:, None] == col[None, :]))  # True: may not attend
        out = self.transformer(torch.cat([self.ref_tokens, queries])[None], mask=blocked)[0, k:]
        return gram_schmidt(self.head(out).float())


def gram_schmidt(x6: torch.Tensor) -> torch.Tensor:
    a, b = x6[:, :3], x6[:, 3:]
    e1 = nn.functional.normalize(a, dim=-1)
    e2 = nn.functional.normalize(b - (e1 * b).sum(-1, keepdim=True) * e1, dim=-1)
    return torch.stack([e1, e2, torch.cross(e1, e2, dim=-1)], dim=-1)


def build(num_refs: int, latent_channels: int = 4, seed: int = 0) -> PeerEffGRot:
    """The peer with random weights (``seed``), ``num_refs`` random references onboarded, in eval mode."""
    torch.manual_seed(seed)
    peer = PeerEffGRot(latent_channels).eval()
    with torch.inference_mode():
        peer.onboard(torch.rand(num_refs, 3, CROP, CROP) * 2 - 1, torch.randn(num_refs, 6))
    return peer


def _under(dtype: str, fn):
    """``fn`` run in inference mode, under bf16 autocast for ``dtype='bfloat16'``."""

    def call():
        with (
            torch.inference_mode(),
            torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bfloat16" else contextlib.nullcontext(),
        ):
            return fn()

    return call


def settings(refs, queries, threads: int = THREADS) -> list[tuple[dict, object, object]]:
    """(row fields, call, encoder-alone call) per dtype, refs and queries, for ``effgrot_jax.benchmark``."""
    torch.set_num_threads(threads)
    out = []
    for num_refs in refs:
        peer = build(num_refs)
        for dtype in DTYPES:
            for num_queries in queries:
                images = torch.rand(num_queries, 3, CROP, CROP) * 2 - 1
                row = {
                    "implementation": f"PyTorch {torch.__version__.split('+')[0]} "
                    f"{'float32' if dtype == 'float32' else 'bf16 autocast'}",
                    "encoder": "taesd (diffusers)",
                    "weights": "random",
                    "net": "d=384 x 12 blocks",
                    "attention": "query_isolation (mask, no K/V cache)",
                    "refs": num_refs,
                    "queries": num_queries,
                    "device": f"cpu, {threads} threads",
                }
                out.append(
                    (
                        row,
                        _under(dtype, lambda p=peer, x=images: p(x)),
                        _under(dtype, lambda p=peer, x=images: p.encoder(x)),
                    )
                )
    return out


def main(argv=None) -> None:
    from effgrot_jax import benchmark

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--refs", type=benchmark._int_list, default=[64])
    parser.add_argument("--queries", type=benchmark._int_list, default=[1, 30])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = benchmark.measure(
        [benchmark.Setting(*s) for s in settings(args.refs, args.queries)], args.repeats, progress=True
    )
    print("\n".join(json.dumps(row) for row in rows) if args.json else benchmark.format_table(rows), flush=True)


if __name__ == "__main__":
    main()
