"""For tests: a two-block transformer on 32x32 crops with a random-init TAESD encoder; seconds a run."""

import ml_collections

from effgrot_jax.configs import cpu


def get_config() -> ml_collections.ConfigDict:
    config = cpu.get_config()
    config.model.update(embed_dim=32, depth=2, num_heads=2, mlp_ratio=2.0)
    config.train.update(num_steps=40, batch_objects=4, num_queries=4, num_refs=(4, 8))
    config.optimizer.update(lr=3e-3, warmup_steps=5, end_lr=1e-4, weight_decay=0.0, grad_clip=1.0)
    config.encoder.update(name="taesd", random_init=True)
    config.data.update(crop_size=32, backgrounds="none", background_variants=1, encode_batch_size=64)
    config.checkpoint.update(every_steps=10, keep=2)
    config.eval.update(every_steps=20, refs=(8,), max_objects=4)
    config.log.every_steps = 1
    return config
