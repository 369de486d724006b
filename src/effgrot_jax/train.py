"""Training: ``python -m effgrot_jax.train --config configs/cpu.py --config.data.path DIR --workdir runs/x``.

Rerunning the same command resumes from the workdir's latest checkpoint (params, optimiser
state, step, rng; the data position is the step, see input_pipeline). Several local devices:
the step runs as one jitted ``shard_map`` over a ``'batch'`` mesh axis, objects split over
devices, gradients and metrics averaged with ``pmean``. Several hosts: start the same command
on every host with ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` set
(or under SLURM / Open MPI, which jax detects itself); every host builds the same global batch
and feeds its own devices' slice.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from effgrot_jax import (
    augment,
    checkpoint,
    dinov2,
    encoders,
    input_pipeline,
    latent_cache,
    model,
    objective,
    photos,
    predictor,
    protocol,
    segmenter,
)
from effgrot_jax.datasets import renders
from effgrot_jax.datasets.types import ObjectViews

AXIS = "batch"


class TrainState(NamedTuple):
    step: jax.Array  # () int32
    params: dict
    opt_state: optax.OptState
    latent_stats: dict  # {'mean': (C,), 'std': (C,)}, fixed
    rng: jax.Array  # (2,) uint32 key data (checkpoint-friendly); step i uses fold_in(wrap_key_data(rng), i)


# ----------------------------------------------------------------------------- the step


def make_optimizer(opt_config, num_steps: int) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """AdamW with linear warmup to ``lr`` and cosine decay to ``end_lr``; decay on weight matrices only."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=opt_config.lr,
        warmup_steps=opt_config.warmup_steps,
        decay_steps=max(num_steps, opt_config.warmup_steps + 1),
        end_value=opt_config.end_lr,
    )
    decay_mask = lambda params: jax.tree.map(lambda p: p.ndim >= 2, params)  # noqa: E731
    adamw = optax.adamw(schedule, weight_decay=opt_config.weight_decay, mask=decay_mask)
    clip = optax.clip_by_global_norm(opt_config.grad_clip) if opt_config.grad_clip > 0 else optax.identity()
    return optax.chain(clip, adamw), schedule


def init_state(net, optimizer, key: jax.Array, latent_shape, latent_stats) -> TrainState:
    """Fresh state for latents of shape (h, w, C); ``key`` a typed PRNG key (``jax.random.key``)."""
    init_key, step_key = jax.random.split(key)
    params = model.init_variables(net, init_key, latent_shape)["params"]
    stats = {k: jnp.asarray(v, jnp.float32) for k, v in latent_stats.items()}
    return TrainState(jnp.zeros((), jnp.int32), params, optimizer.init(params), stats, jax.random.key_data(step_key))


def train_step(
    state: TrainState,
    batch: dict,
    object_keys: jax.Array,
    *,
    net,
    optimizer,
    schedule,
    rotation_augmentation: bool,
    retrieval=None,
):
    """One optimisation step on this device's objects; call inside a mapping over axis ``'batch'``.

    batch: see input_pipeline (B_local objects); object_keys (B_local,) PRNG keys, one per object.
    retrieval: ``config.train.retrieval`` (weight, target_deg), used by a net with a retrieval head.
    Returns the new state and metrics averaged over all devices (identical on every device).
    """
    ref_rot, query_rot = batch["ref_rotations"], batch["query_rotations"]
    if rotation_augmentation:
        ref_rot, query_rot = jax.vmap(objective.augment_rotations)(object_keys, ref_rot, query_rot)

    def loss_fn(params):
        variables = {"params": params, "latent_stats": state.latent_stats}
        per_object = functools.partial(objective.object_loss, net, variables, retrieval=retrieval)
        losses, metrics = jax.vmap(per_object)(batch["ref_latents"], ref_rot, batch["query_latents"], query_rot)
        return jax.lax.pmean(jnp.mean(losses), AXIS), jax.lax.pmean(jax.tree.map(jnp.mean, metrics), AXIS)

    # The params are replicated (device-invariant) inside shard_map, so their gradient is reduced
    # over the axis by autodiff itself; differentiating the pmean'd loss makes that reduction the
    # average of the devices' gradients (a pmean of the gradients afterwards would be a no-op).
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, **metrics, "grad_norm": optax.tree.norm(grads), "lr": schedule(state.step)}
    return state._replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def make_mesh(devices=None) -> Mesh:
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (AXIS,))


def make_train_step(net, optimizer, schedule, mesh: Mesh, rotation_augmentation: bool = True, retrieval=None):
    """``step(state, batch, rng) -> (state, metrics)``: jitted, objects sharded over ``mesh``.

    Per-object augmentation keys are split from ``rng`` for the global batch before sharding, so
    the result does not depend on the number of devices.
    """
    per_device = functools.partial(
        train_step,
        net=net,
        optimizer=optimizer,
        schedule=schedule,
        rotation_augmentation=rotation_augmentation,
        retrieval=retrieval,
    )
    sharded = jax.shard_map(per_device, mesh=mesh, in_specs=(P(), P(AXIS), P(AXIS)), out_specs=(P(), P()))

    @functools.partial(jax.jit, donate_argnums=0)
    def step(state, batch, rng):
        object_keys = jax.random.split(rng, batch["ref_latents"].shape[0])
        return sharded(state, batch, object_keys)

    return step


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Global numpy batch (identical on every host) -> jax arrays split over the mesh's devices by object."""
    sharding = NamedSharding(mesh, P(AXIS))
    return {k: jax.make_array_from_callback(v.shape, sharding, lambda index, v=v: v[index]) for k, v in batch.items()}


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


def local_copy(tree):
    """This host's copy of replicated arrays (a global array may span devices of other hosts)."""
    return jax.tree.map(lambda x: x.addressable_data(0), tree)


# ----------------------------------------------------------------------------- validation


class ValSet(NamedTuple):
    """Held-out objects and their latents, encoded once: what training validates on.

    objects: ObjectViews (names numbered: objects of several datasets may share a name; images may
    be None). latents: per object (pool latents (V, h, w, C), query latents (V, h, w, C) or None).
    """

    objects: list
    latents: list


def validate(bundle: predictor.Predictor, val_set: ValSet, refs) -> dict[str, float]:
    """Acc@15 of the model and of the nearest-reference oracle on ``val_set`` by ``protocol`` (the
    evaluation CLI's protocol and metrics). Keys ``val/acc15@K``, ``val/oracle_acc15@K`` and for a net
    with a retrieval head ``val/retrieval_acc15@K`` (averages over objects).
    """
    results = protocol.evaluate_objects(bundle, val_set.objects, refs, latents=val_set.latents)["refs"]
    prefixes = {"model": "", "oracle": "oracle_", protocol.RETRIEVAL: "retrieval_"}
    return {
        f"val/{prefixes[method]}acc15@{k}": entry[method]["acc15"]
        for k, entry in results.items()
        for method in protocol.methods_of(bundle)
        if method in prefixes
    }


def cached_val_set(
    data: latent_cache.CachedLatents, max_objects: int, reference_data: latent_cache.CachedLatents | None = None
) -> ValSet:
    """The first ``max_objects`` held-out objects of the training caches, on each view's first
    background variant; references from ``reference_data`` where given (the same objects cached another way)."""
    objects = [
        ObjectViews(f"{i}/{name}", None, rots, None) for i, (name, rots) in enumerate(zip(data.names, data.rotations))
    ]
    pools = data if reference_data is None else reference_data
    latents = [(pool[:, 0], x[:, 0]) for pool, x in zip(pools.latents, data.latents)]
    return ValSet(objects[:max_objects], latents[:max_objects])


def detector_val_set(objects, encoder, crop_size: int, eval_config, seed: int, query_encoder=None) -> ValSet:
    """Held-out ObjectViews (with masks) as issue 8's photo rows show them (``augment.detector_views``):
    every view on a crop of a photo from ``eval_config.photos`` (a folder or a split of
    ``effgrot_jax.photos``; "" takes ``train``, so no test photo steers training), the queries also cropped
    with a box shifted and scaled by up to ``eval_config.query_jitter``; references keep the
    ground-truth box. Queries are encoded by ``query_encoder`` where given (a model's
    ``Predictor.query_encoder``), else as references. Deterministic in ``seed``."""
    backgrounds = str(photos.folder(eval_config.photos or "train"))
    shown = augment.detector_views(objects, backgrounds, eval_config.query_jitter, seed)

    def encode(images, by=encoder):
        return encoders.encode(by, encoders.resize_square(images, crop_size))

    latents = [(encode(obj.images), encode(obj.query_images, query_encoder or encoder)) for obj in shown]
    # The reference images stay for a model whose in-plane policy rolls references (inplane.py).
    numbered = [obj._replace(name=f"{i}/{obj.name}", query_images=None) for i, obj in enumerate(shown)]
    return ValSet(numbered, latents)


# ----------------------------------------------------------------------------- the run


def _check_config(config) -> None:
    if not config.data.path:
        raise ValueError("`config.data.path` is not set: pass --config.data.path=DATASET_DIR")
    if config.train.num_steps < 1:
        raise ValueError(f"`config.train.num_steps` must be >= 1, got {config.train.num_steps}")
    if config.data.crop_size % 8:
        raise ValueError(f"`config.data.crop_size` must be a multiple of 8, got {config.data.crop_size}")
    if config.data.separate_references and config.data.on_the_fly_encoding:
        raise ValueError("`config.data.separate_references` needs cached latents; unset `on_the_fly_encoding`")
    if config.data.grey_object_prob > 0 and config.data.on_the_fly_encoding:
        raise ValueError("`config.data.grey_object_prob` needs cached latents; unset `on_the_fly_encoding`")
    if config.train.batch_objects % jax.device_count():
        raise ValueError(
            f"`config.train.batch_objects`={config.train.batch_objects} must be divisible by the "
            f"number of devices ({jax.device_count()})"
        )


def _check_workdir(workdir: Path, encoder) -> None:
    """A workdir started with another encoder must not be resumed with this one."""
    info_file = workdir / "encoder.json"
    if info_file.exists():
        stored = json.loads(info_file.read_text())
        if stored["fingerprint"] != encoder.fingerprint:
            raise ValueError(
                f"workdir {workdir} was trained with encoder {stored['fingerprint']!r}, "
                f"but the config gives {encoder.fingerprint!r}; use another --workdir"
            )


def data_paths(config) -> list[Path]:
    """``config.data.path``: one dataset folder, or several separated by commas (trained on as one)."""
    paths = [Path(p).expanduser() for p in str(config.data.path).split(",") if p.strip()]
    for path in paths:
        if not path.is_dir():
            raise ValueError(f"`config.data.path` {str(path)!r} does not exist or is not a directory")
    return paths


def _concat(parts: list[latent_cache.CachedLatents]) -> latent_cache.CachedLatents:
    fields = latent_cache.CachedLatents._fields
    return latent_cache.CachedLatents(*([x for part in parts for x in getattr(part, field)] for field in fields))


def _open_data(config, encoder, progress: bool, query_encoder=None):
    """Validates the datasets; returns (training batches, ValSet or None, latent stats, (h, w, C)).
    ``query_encoder``: the detector-view validation's queries' (:func:`detector_val_set`).

    The ValSet: the first ``config.eval.max_objects`` objects of the datasets' 'val' splits, from
    the training caches, or with ``config.eval.detector_views`` as :func:`detector_val_set` shows them.
    """
    d, t = config.data, config.train
    datasets = []  # (path, dataset, train names, val names)
    for data_path in data_paths(config):
        dataset = renders.open_renders(data_path)
        if not dataset.complete:
            print(f"warning: {data_path} is still being rendered (or its render was interrupted)", file=sys.stderr)
        train_names = list(dataset.object_names("train"))
        if not train_names:
            raise ValueError(f"dataset {data_path} has no objects in its 'train' split")
        views = {o["name"]: int(o["num_views"]) for o in dataset.manifest["objects"]}
        input_pipeline.check_sampling([views[n] for n in train_names], train_names, 1, t.num_refs, t.num_queries)
        val_names = [n for n in dataset.object_names("val") if views[n] > max(config.eval.refs)]
        datasets.append((data_path, dataset, train_names, val_names))
    if sum(len(train) for _, _, train, _ in datasets) < t.batch_objects:
        raise ValueError(
            f"`config.train.batch_objects`={t.batch_objects} but the training splits have only "
            f"{sum(len(train) for _, _, train, _ in datasets)} objects"
        )

    roles = {"queries": (d.corruption, d.background_variants)}  # role -> (corruption, variants)
    if d.separate_references:
        roles["references"] = (d.reference_corruption, d.reference_variants)
    train_parts, val_parts = {role: [] for role in roles}, {role: [] for role in roles}
    for data_path, dataset, train_names, val_names in datasets:
        val_names = val_names[: config.eval.max_objects - sum(len(v.names) for v in val_parts["queries"])]
        for role, (corruption, variants) in roles.items():
            build = functools.partial(
                latent_cache.build,
                dataset,
                data_path,
                encoder,
                crop_size=d.crop_size,
                backgrounds=d.backgrounds,
                variants=variants,
                batch_size=d.encode_batch_size,
                progress=progress,
                corruption=augment.Corruption(**corruption.to_dict()),
                mix=augment.BackgroundMix(**d.background_mix.to_dict()),
                grey_object_prob=d.grey_object_prob,
            )
            if val_names and not config.eval.detector_views:
                val_parts[role].append(latent_cache.load(build(val_names), val_names))
            # The latent statistics come from the cache even when encoding on the fly (one fixed background draw).
            train_parts[role].append(latent_cache.load(build(train_names), train_names))
    train_data = _concat(train_parts["queries"])
    val_set = None
    if config.eval.detector_views:
        held_out = [(dataset, n) for _, dataset, _, val_names in datasets for n in val_names][: config.eval.max_objects]
        if held_out:
            val_objects = [dataset.load(name) for dataset, name in held_out]
            val_set = detector_val_set(val_objects, encoder, d.crop_size, config.eval, config.seed, query_encoder)
    elif val_parts["queries"]:
        references = _concat(val_parts["references"]) if d.separate_references else None
        val_set = cached_val_set(_concat(val_parts["queries"]), config.eval.max_objects, references)
    reference_data = _concat(train_parts["references"]) if d.separate_references else None
    if d.on_the_fly_encoding:
        objects = [dataset.load(n) for _, dataset, train_names, _ in datasets for n in train_names]
        encode = encoders.make_batched_encode(encoder, d.encode_batch_size)
        batches = input_pipeline.OnTheFlyBatches(
            objects, encode, config.seed, t.batch_objects, t.num_refs, t.num_queries, d.crop_size, d.backgrounds
        )
    else:
        batches = input_pipeline.LatentBatches(
            train_data, config.seed, t.batch_objects, t.num_refs, t.num_queries, reference_data
        )
    return batches, val_set, latent_cache.latent_stats(train_data.latents), train_data.latents[0].shape[2:]


# Blocks appended to a trained net start with LayerScale gammas at most this, so as nearly the identity.
GROWN_BLOCK_MAX_GAMMA = 1e-3


def _load_init_checkpoint(config, encoder) -> predictor.Predictor:
    """The trained model ``config.init.checkpoint`` names, checked against this run's encoder and
    network. The network may grow the trained one, starting where it is: add a stem it lacks
    (which starts as the identity) and append blocks (``config.model.depth`` larger, with
    ``layerscale_init`` <= GROWN_BLOCK_MAX_GAMMA; the trained blocks keep their own gammas)."""
    try:
        trained = predictor.load(config.init.checkpoint, encoder)
    except ValueError as error:
        raise ValueError(f"`config.init.checkpoint` {config.init.checkpoint}: {error}") from None
    net, old = model.net_from_config(config.model), trained.net
    grown = {"stem_width": net.stem_width, "depth": net.depth, "layerscale_init": net.layerscale_init}
    same_rest = old.clone(**grown, retrieval_dim=net.retrieval_dim) == net
    stem_ok = net.stem_width == old.stem_width or old.stem_width == 0
    if not (same_rest and stem_ok and net.depth >= old.depth):
        raise ValueError(
            f"`config.init.checkpoint` {config.init.checkpoint} has network {old}, but `config.model` gives {net}"
        )
    if net.depth > old.depth and net.layerscale_init > GROWN_BLOCK_MAX_GAMMA:
        raise ValueError(
            f"`config.model.depth` {net.depth} appends blocks to the {old.depth} of `config.init.checkpoint`: "
            f"set `config.model.layerscale_init` <= {GROWN_BLOCK_MAX_GAMMA} so that they start as the identity"
        )
    return trained


def check_finite(metrics_by_step: list[dict], first_step: int) -> None:
    """Raises FloatingPointError naming the first step (``first_step`` is the first entry's) and
    metric that is NaN or infinite."""
    for offset, metrics in enumerate(metrics_by_step):
        for name, value in metrics.items():
            if not np.isfinite(float(value)):
                raise FloatingPointError(
                    f"training diverged: `{name}` is {float(value)} at step {first_step + offset}; "
                    "the last checkpoint before it is kept"
                )


class MetricsLog:
    """metrics.jsonl + TensorBoard; on resume, drops entries past the restored step."""

    def __init__(self, workdir: Path, start_step: int, enabled: bool):
        self.enabled = enabled
        self.path = workdir / "metrics.jsonl"
        if not enabled:
            return
        if self.path.exists():
            kept = [
                line for line in self.path.read_text().splitlines() if line and json.loads(line)["step"] <= start_step
            ]
            self.path.write_text("".join(line + "\n" for line in kept))
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(workdir / "tensorboard"), purge_step=start_step + 1 if start_step else None)

    def write(self, step: int, metrics: dict) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")
        for name, value in metrics.items():
            self.writer.add_scalar(name, value, step)
        self.writer.flush()


def train_and_evaluate(config, workdir, progress: bool = True, encoder=None) -> TrainState:
    """Trains (or resumes) the run in ``workdir``; returns the final state.

    ``encoder``: an ``encoders.Encoder`` to use instead of the one ``config.encoder`` names (tests,
    custom encoders); its fingerprint is saved with the checkpoints and keys the latent cache (with
    ``config.segmenter.path``, the fingerprint of the segmenter in front of it keys the cache).
    """
    workdir = Path(workdir).absolute()
    _check_config(config)
    encoder = encoders.from_config(config.encoder) if encoder is None else encoder
    seg = predictor.configured_segmenter(config)
    image_encoder = encoder if seg is None else segmenter.in_front_of(encoder, seg)
    queries_apart = seg is not None and segmenter.queries_apart(seg)
    query_encoder = segmenter.in_front_of(encoder, segmenter.for_queries(seg)) if queries_apart else None
    _check_workdir(workdir, image_encoder)
    is_main = jax.process_index() == 0
    start_from = _load_init_checkpoint(config, encoder) if config.init.checkpoint else None
    batches, val_set, stats, latent_shape = _open_data(config, image_encoder, progress and is_main, query_encoder)
    if start_from is not None:
        stats = start_from.variables["latent_stats"]
    workdir.mkdir(parents=True, exist_ok=True)
    if is_main:
        (workdir / "config.json").write_text(config.to_json(indent=1))
        info = {"name": image_encoder.name, "fingerprint": image_encoder.fingerprint}
        (workdir / "encoder.json").write_text(json.dumps(info))

    net = model.net_from_config(config.model)
    optimizer, schedule = make_optimizer(config.optimizer, config.train.num_steps)
    mesh = make_mesh()
    init = jax.jit(init_state, static_argnums=(0, 1, 3))
    state = replicate(init(net, optimizer, jax.random.key(config.seed), tuple(latent_shape), stats), mesh)
    if config.init.dinov2_path:
        variables = dinov2.load_dinov2(config.init.dinov2_path, {"params": state.params, "latent_stats": stats})
        state = replicate(
            state._replace(params=variables["params"], opt_state=optimizer.init(variables["params"])), mesh
        )
    if start_from is not None:
        params = model.merge_params(local_copy(state.params), start_from.variables["params"])
        state = replicate(state._replace(params=params, opt_state=optimizer.init(params)), mesh)
    mgr = checkpoint.manager(workdir, keep=config.checkpoint.keep)
    if mgr.latest_step() is not None:
        state = checkpoint.restore_state(mgr, mgr.latest_step(), state)
    metadata = {
        "config": json.loads(config.to_json()),
        "encoder_name": encoder.name,
        "encoder_fingerprint": encoder.fingerprint,
        "image_encoder_fingerprint": image_encoder.fingerprint,  # with the segmenter in front, if any
        "latent_shape": list(latent_shape),
    }
    step_fn = make_train_step(
        net, optimizer, schedule, mesh, config.train.rotation_augmentation, config.train.retrieval
    )
    bundle = functools.partial(
        predictor.Predictor, net, encoder=encoder, crop_size=config.data.crop_size, segmenter=seg
    )
    state = train_loop(
        config, state, step_fn, batches, val_set, bundle, mesh, mgr, metadata, workdir, progress and is_main
    )
    mgr.wait_until_finished()
    return state


def train_loop(config, state, step_fn, batches, val_set, bundle, mesh, mgr, metadata, workdir, progress) -> TrainState:
    """Steps from ``state.step`` to ``config.train.num_steps``: logs, validates, checkpoints, plots.
    ``bundle(variables)``: the predictor that validation evaluates."""
    start, num_steps = int(local_copy(state.step)), config.train.num_steps
    log = MetricsLog(workdir, start, jax.process_index() == 0)
    pending, last_time, last_step = [], time.perf_counter(), start
    bar = tqdm(total=num_steps, initial=start, desc="train", unit="step", disable=not progress, dynamic_ncols=True)
    for step in range(start, num_steps):
        rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), step)
        state, metrics = step_fn(state, shard_batch(batches(step), mesh), rng)
        pending.append(local_copy(metrics))
        done = step + 1
        bar.update(1)
        flush_every = (config.log.every_steps, config.eval.every_steps, config.checkpoint.every_steps)
        if done == num_steps or any(done % every == 0 for every in flush_every):
            check_finite(pending, last_step + 1)  # before anything is logged, validated or checkpointed
        if done % config.log.every_steps == 0 or done == num_steps:
            averaged = {k: float(np.mean([float(m[k]) for m in pending])) for k in pending[0]}
            now = time.perf_counter()
            averaged["steps_per_s"] = (done - last_step) / max(now - last_time, 1e-9)
            pending, last_time, last_step = [], now, done
            bar.set_postfix(loss=f"{averaged['loss']:.4f}", acc15=f"{averaged['train_acc15']:.1f}")
            log.write(done, averaged)
        if val_set is not None and (done % config.eval.every_steps == 0 or done == num_steps):
            variables = local_copy({"params": state.params, "latent_stats": state.latent_stats})
            results = validate(bundle(variables), val_set, config.eval.refs)
            log.write(done, results)
            bar.write(f"step {done}: " + ", ".join(f"{k} {v:.1f}" for k, v in results.items()))
        if done % config.checkpoint.every_steps == 0 or done == num_steps:
            checkpoint.save(mgr, done, state, metadata)
    bar.close()
    if jax.process_index() == 0 and log.path.exists():
        from effgrot_jax import plotting

        plotting.plot_curves(log.path, workdir / "curves.png")
    return state


def maybe_initialize_distributed() -> None:
    """``jax.distributed.initialize()`` under a multi-host launcher (explicit JAX_* variables, SLURM, Open MPI)."""
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS") or env.get("COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=env.get("JAX_COORDINATOR_ADDRESS") or env["COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]) if "JAX_NUM_PROCESSES" in env else None,
            process_id=int(env["JAX_PROCESS_ID"]) if "JAX_PROCESS_ID" in env else None,
        )
    elif int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        jax.distributed.initialize()


def main(argv=None) -> None:
    from absl import app, flags
    from ml_collections import config_flags

    config_flag = config_flags.DEFINE_config_file("config", None, "training config file", lock_config=True)
    workdir_flag = flags.DEFINE_string("workdir", None, "run folder (checkpoints, logs); rerun to resume")
    flags.mark_flags_as_required(["config", "workdir"])

    def run(_):
        maybe_initialize_distributed()
        try:
            train_and_evaluate(config_flag.value, workdir_flag.value)
        except (ValueError, FloatingPointError) as error:
            sys.exit(f"error: {error}")

    app.run(run, argv=argv)


if __name__ == "__main__":
    main()
