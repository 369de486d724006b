"""Training the foreground segmenter: ``python -m effgrot_jax.train_segmenter --config
configs/segmenter.py --config.data.path DIR[,DIR...] --workdir runs/segmenter``.

Every step draws ``batch_size`` stored views (masks from their alpha), composites them on
``background_mix`` backgrounds and applies ``corruption`` (augment.py), on the CPU with a numpy
Generator seeded by (seed, step): the same command gives the same curve, and a rerun resumes
from the latest checkpoint. Loss: per-pixel binary cross-entropy (thin parts' pixels weighted by
``train.thin_weight``, :func:`segmenter_objective.thin_parts`) plus soft Dice. ``init.checkpoint`` (a folder with a
saved segmenter, e.g. a model folder) starts from that segmenter instead of a random one. The trained
segmenter is written to ``WORKDIR/segmenter`` (segmenter.save); ``predictor attach-segmenter``
puts it into a model folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from effgrot_jax import augment, checkpoint, photos, segmenter
from effgrot_jax import backgrounds as bg
from effgrot_jax.datasets import renders
from effgrot_jax.files import write_text_atomic
from effgrot_jax.segmenter_objective import Views, batch, iou, loss_fn

EXPORT = "segmenter"


class SegState(NamedTuple):
    step: jax.Array
    variables: dict
    opt_state: optax.OptState


def load_views(parts, crop_size: int) -> Views:
    """Every view of the objects of ``parts`` ((RenderedDataset, names) pairs), each ``crop_size`` px."""
    images, masks = [], []
    for dataset, names in parts:
        for name in tqdm(names, desc=f"views of {dataset.root.name}", leave=False):
            views = dataset.load(name)
            if views.images.shape[1] != crop_size:
                raise ValueError(
                    f"{dataset.root}: views are {views.images.shape[1]} px, the config's crop_size is {crop_size}"
                )
            images.append(views.images)
            masks.append(views.masks)
    return Views(np.concatenate(images), np.concatenate(masks))


def train_and_evaluate(config, workdir) -> Path:
    workdir = Path(workdir).expanduser()
    folders = [f for f in config.data.path.split(",") if f]
    if not folders:
        raise ValueError("`--config.data.path` is empty: give one or more data_gen folders, comma-separated")
    if not 0 <= config.train.warmup_steps < config.train.num_steps:
        raise ValueError(
            f"need 0 <= train.warmup_steps < train.num_steps, got {config.train.warmup_steps}, {config.train.num_steps}"
        )
    for name in ("grey_object_prob", "stub_prob"):
        if not 0 <= config.data[name] <= 1:
            raise ValueError(f"`data.{name}` must be in [0, 1], got {config.data[name]}")
    if config.train.thin_weight < 0:
        raise ValueError(f"`train.thin_weight` must be >= 0, got {config.train.thin_weight}")
    if config.data.val_objects < 1:
        raise ValueError(f"`data.val_objects` must be >= 1 (held out for validation), got {config.data.val_objects}")
    widths = tuple(config.widths)
    segmenter.check_widths(widths, config.data.crop_size)
    init_folder = config.init.checkpoint
    start_from = segmenter.load(Path(init_folder).expanduser()) if init_folder else None
    if start_from is not None and tuple(start_from.widths) != widths:
        raise ValueError(
            f"`init.checkpoint` {init_folder} has widths {tuple(start_from.widths)}, the config's are {widths}"
        )
    corruption = augment.Corruption(**config.data.corruption.to_dict())
    source = augment.BackgroundMix(**config.data.background_mix.to_dict()).source()
    datasets = [renders.open_renders(Path(f).expanduser()) for f in folders]
    val_count, max_objects = config.data.val_objects, config.data.max_objects
    held_out = datasets[0].object_names()[-val_count:]
    train_parts = [
        (d, [n for n in d.object_names() if d is not datasets[0] or n not in held_out][:max_objects]) for d in datasets
    ]
    train_views = load_views(train_parts, config.data.crop_size)
    val_views = load_views([(datasets[0], held_out)], config.data.crop_size)
    val_pool = bg.load_backgrounds(photos.photo_dir("val"))
    val_source = lambda rng, n, size: bg.random_crops(rng, val_pool, n, size)  # noqa: E731
    val_images, val_masks = batch(val_views, np.random.default_rng([config.seed, 1]), 512, corruption, val_source)

    schedule = optax.warmup_cosine_decay_schedule(
        0.0, config.train.lr, config.train.warmup_steps, config.train.num_steps, config.train.end_lr
    )
    optimizer = optax.adamw(schedule, weight_decay=1e-4)
    if start_from is None:
        variables = segmenter.init_variables(jax.random.key(config.seed), widths, config.data.crop_size)
    else:
        variables = start_from.variables
    state = SegState(jnp.zeros((), jnp.int32), variables, optimizer.init(variables))
    mgr = checkpoint.manager(workdir, keep=2)
    start = checkpoint.latest_step(workdir)
    if start:
        state = checkpoint.restore_state(mgr, start, state)

    @jax.jit
    def train_step(state: SegState, images, masks):
        loss, grads = jax.value_and_grad(lambda v: loss_fn(widths, v, images, masks, config.train.thin_weight))(
            state.variables
        )
        updates, opt_state = optimizer.update(grads, state.opt_state, state.variables)
        return SegState(state.step + 1, optax.apply_updates(state.variables, updates), opt_state), loss

    predict = jax.jit(lambda v, x: segmenter.foreground(widths, v, x))
    losses = []
    with (workdir / "metrics.jsonl").open("a") as log:
        for step in tqdm(
            range(start, config.train.num_steps), initial=start, total=config.train.num_steps, desc="segmenter"
        ):
            rng = np.random.default_rng([config.seed, 0, step])
            images, masks = batch(
                train_views,
                rng,
                config.train.batch_size,
                corruption,
                source,
                config.data.grey_object_prob,
                config.data.stub_prob,
            )
            state, loss = train_step(state, images, masks)
            losses.append(float(loss))
            done = step + 1
            if done % config.train.every_steps == 0 or done == config.train.num_steps:
                # checkpoint first: a run killed in between resumes here and logs no step twice
                checkpoint.save(mgr, done, state, {"config": config.to_json()})
                val_iou = iou(np.asarray(predict(state.variables, val_images)), val_masks)
                record = {"step": done, "loss": float(np.mean(losses)), "val_iou": val_iou}
                log.write(json.dumps(record) + "\n")
                log.flush()
                tqdm.write(json.dumps(record))
                losses = []
    out = segmenter.save(workdir / EXPORT, segmenter.Segmenter(widths, jax.device_get(state.variables)))
    write_text_atomic(workdir / "config.json", config.to_json(indent=1))
    return out


def main(argv=None) -> None:
    from absl import app, flags
    from ml_collections import config_flags

    config_flag = config_flags.DEFINE_config_file("config", None, "segmenter config file", lock_config=True)
    workdir_flag = flags.DEFINE_string("workdir", None, "run folder (checkpoints, metrics); rerun to resume")
    flags.mark_flags_as_required(["config", "workdir"])

    def run(_):
        try:
            print(train_and_evaluate(config_flag.value, workdir_flag.value))
        except ValueError as error:
            sys.exit(f"error: {error}")

    app.run(run, argv=argv)


if __name__ == "__main__":
    main()
