"""Training speed on synthetic latents: ``python -m effgrot_jax.train_benchmark --config configs/cpu.py``.

For every K in ``config.train.num_refs``: compiles the step, runs ``--warmup`` steps, then
``--repeats`` timed runs of ``--steps`` steps each; prints the median seconds a step and steps/s,
and the mean over the K choices (what a run that draws K uniformly sees). Not a test.
"""

from __future__ import annotations

import json
import statistics
import time

import jax
import numpy as np

from effgrot_jax import model, rotations, train
from effgrot_jax.encoders import sdvae, taesd


def latent_channels(encoder_name: str) -> int:
    return sdvae.LATENT_CHANNELS if encoder_name == "sdvae" else taesd.VARIANTS[encoder_name][0]


def benchmark(config, warmup: int = 3, repeats: int = 5, steps: int = 10) -> dict:
    t = config.train
    h = config.data.crop_size // 8
    latent_shape = (h, h, latent_channels(config.encoder.name))
    net = model.net_from_config(config.model)
    optimizer, schedule = train.make_optimizer(config.optimizer, t.num_steps)
    mesh = train.make_mesh()
    stats = {"mean": np.zeros(latent_shape[-1], np.float32), "std": np.ones(latent_shape[-1], np.float32)}
    init = jax.jit(train.init_state, static_argnums=(0, 1, 3))
    state = train.replicate(init(net, optimizer, jax.random.key(0), latent_shape, stats), mesh)
    step_fn = train.make_train_step(net, optimizer, schedule, mesh, t.rotation_augmentation)
    rng = np.random.default_rng(0)
    per_k = {}
    for k in t.num_refs:
        views = k + t.num_queries
        latents = rng.normal(size=(t.batch_objects, views) + latent_shape).astype(np.float16)
        rots = np.asarray(rotations.random_rotations(jax.random.key(k), (t.batch_objects, views)))
        batch = train.shard_batch(
            {
                "ref_latents": latents[:, :k],
                "ref_rotations": rots[:, :k],
                "query_latents": latents[:, k:],
                "query_rotations": rots[:, k:],
            },
            mesh,
        )
        for i in range(warmup):
            state, metrics = step_fn(state, batch, jax.random.key(i))
        jax.block_until_ready(metrics)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            for i in range(steps):
                state, metrics = step_fn(state, batch, jax.random.key(i))
            jax.block_until_ready(metrics)
            times.append((time.perf_counter() - start) / steps)
        per_k[k] = statistics.median(times)
    mean_s = float(np.mean(list(per_k.values())))
    return {
        "devices": jax.device_count(),
        "params": model.parameter_count(state.params),
        "seconds_per_step": {str(k): round(v, 5) for k, v in per_k.items()},
        "mean_seconds_per_step": round(mean_s, 5),
        "steps_per_s": round(1.0 / mean_s, 2),
    }


def main(argv=None) -> None:
    from absl import app, flags
    from ml_collections import config_flags

    config_flag = config_flags.DEFINE_config_file("config", None, "training config file")
    warmup = flags.DEFINE_integer("warmup", 3, "untimed steps per K after compiling")
    repeats = flags.DEFINE_integer("repeats", 5, "timed runs per K (the median is reported)")
    steps = flags.DEFINE_integer("steps", 10, "steps per timed run")
    flags.mark_flags_as_required(["config"])

    def run(_):
        result = benchmark(config_flag.value, warmup.value, repeats.value, steps.value)
        print(json.dumps({"config": config_flags.get_config_filename(flags.FLAGS["config"]), **result}))

    app.run(run, argv=argv)


if __name__ == "__main__":
    main()
