"""What trains well from random init on a 2-core CPU in about an hour, with TAEF2 latents.

From FINDINGS.md: d=256, 6 blocks, 4 heads, MLP 1024; 8 objects x 30 queries; training
references drawn from {16, 32, 64} each step (the model then interpolates between sparse
references); AdamW, 200 warmup steps to 3e-4, cosine to 1e-5, weight decay 0.05. FINDINGS ran
6,000 steps and says precision with dense references is where the gains are, so this trains longer:
16,000 steps at 0.15-0.23 s a step (train_benchmark, mean over K) is about an hour.

    python -m effgrot_jax.train --config configs/cpu.py --config.data.path data/renders --workdir runs/cpu
"""

import ml_collections

from effgrot_jax.configs import paper


def get_config() -> ml_collections.ConfigDict:
    config = paper.get_config()
    config.model.update(embed_dim=256, depth=6, num_heads=4, mlp_ratio=4.0)
    config.train.update(num_steps=16000, batch_objects=8, num_queries=30, num_refs=(16, 32, 64))
    config.optimizer.update(lr=3e-4, warmup_steps=200, end_lr=1e-5, weight_decay=0.05, grad_clip=1.0)
    config.encoder.name = "taef2"
    config.data.update(backgrounds="none", background_variants=1)
    config.checkpoint.update(every_steps=1000, keep=3)
    config.eval.update(every_steps=2000, refs=(16, 32, 64), max_objects=20)
    config.log.every_steps = 50
    return config
