"""Test-time adaptation: the net fine-tuned on one object's own references when it is onboarded.

The K references a user onboards are labelled views of exactly the object the queries will show.
Each step holds out a share of them, predicts the held-out ones from the rest with the training
objective (:func:`objective.object_loss`, every rotation right-multiplied by one random rotation as
in training, :func:`objective.augment_rotations`), and takes an AdamW step. The encoder (and a
segmenter, unless :func:`adapt_segmenter` below adapts it) stay frozen; only the net's parameters move,
so the result is one set of parameters per object. In-plane rolled copies of a view (inplane.py) are
one viewpoint (:func:`confidence.viewpoints`): adaptation sees every copy, the copies of a held-out view
held out together, so no view is predicted from its own rolled copy; the net then adapts on the same reference set it predicts from. Without
``all_copies`` it sees the first copy of each only (5x fewer tokens per step, and measured worse:
RESULTS.md, "Session 16").

    params = adapt.adapt_params(net, variables, ref_latents, ref_rotations, adapt.AdaptConfig(steps=100))

Measured on unseen objects in experiments/RESULTS.md ("Session 15: test-time adaptation"); ``Predictor.onboard``
applies it where the model's ``adapt_steps`` is above zero.

:func:`adapt_segmenter` does the same for a segmenter where the references come with their masks (rendered
from a mesh, or photos with masks): each step cuts ``batch_size`` of them out by their masks, puts them on the
backgrounds and corruption the shipped segmenter was trained with (:func:`segmenter_views`) and takes an AdamW
step on the segmenter's loss (``segmenter_objective.loss_fn``). The object's own thin parts and colours are then
its training data ("Session 37" in experiments/RESULTS.md).

    seg = adapt.adapt_segmenter(seg, ref_images, ref_masks, adapt.SegmenterAdaptConfig(steps=100))[0]

With masks the net's adaptation can also be shown queries as they will come: :func:`query_views` puts V
copies of every reference on those photos, cropped and corrupted as a detector would, and
:func:`adapt_params` given their latents predicts each held-out reference half the time from itself and
half the time from one of its copies (the kept references stay clean, as they are at prediction time;
"Session 39" and "Session 40" in experiments/RESULTS.md).

    copies = adapt.query_views(ref_images, ref_masks, 4)                 # (4, K, S, S, 3) uint8
    query_latents = np.stack([bundle.encode_queries(c) for c in copies])  # (4, K, h, w, C), as queries are encoded
    params = adapt.adapt_params(net, variables, ref_latents, ref_rotations, config, query_latents)[0]

Where more labelled views of the object exist than the references (renders of its mesh), they can be
the queries instead: given ``extra`` (:class:`ExtraViews`), each split predicts ``config.extra_batch``
of them from the whole reference set, the set the object is then onboarded with ("Session 41" in
experiments/RESULTS.md). :func:`split_extra` holds some of them out, to check the adapted net on.

    extra = adapt.ExtraViews(bundle.encode(extra_images), extra_rotations)  # (N, h, w, C), (N, 3, 3)
    params = adapt.adapt_params(net, variables, ref_latents, ref_rotations, config, extra=extra)[0]
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from effgrot_jax import augment, confidence, objective, segmenter_objective
from effgrot_jax import segmenter as seg_lib


class AdaptConfig(NamedTuple):
    """``steps`` AdamW steps at ``learning_rate`` (gradients clipped to norm 1); each step averages
    ``splits`` random splits of the viewpoints, ``held_out`` of them (at least one) predicted from
    the others; ``seed`` draws the splits and the rotation augmentation; ``all_copies``: adapt on every
    in-plane rolled copy of a viewpoint (False: on the first only); ``extra_batch``: where
    :func:`adapt_params` is given extra views, each split predicts this many of them from every reference
    instead (``held_out`` and ``all_copies`` then play no part)."""

    steps: int = 100
    learning_rate: float = 3e-5
    splits: int = 4
    held_out: float = 0.25
    seed: int = 0
    all_copies: bool = True
    extra_batch: int = 16


class ExtraViews(NamedTuple):
    """Labelled views of the object besides its references, to adapt on (and where the estimate can
    differ from the regression, a part of them to choose it on, :func:`split_extra`): latents (N, h, w, C)
    (``Predictor.onboard`` encodes them as references are, and their query-like copies as queries are) and
    rotations (N, 3, 3)."""

    latents: np.ndarray
    rotations: np.ndarray


CHECK_EVERY = 8  # split_extra: every 8th viewpoint of the extra views is held out of adaptation


def split_extra(extra: ExtraViews, every: int = CHECK_EVERY) -> tuple[ExtraViews, ExtraViews | None]:
    """``(kept, held)``: ``extra`` split by viewpoint (a render and its query-like copy carry the same
    rotation), the views of every ``every``-th viewpoint in order of first appearance held out of
    adaptation, to check the adapted net on views it has not fitted (``Predictor.onboard_latents``
    chooses the object's estimate on them); ``(extra, None)`` where there is one viewpoint only."""
    rots = np.asarray(extra.rotations, np.float32)
    _, first, viewpoint = np.unique(rots.reshape(-1, 9), axis=0, return_index=True, return_inverse=True)
    if len(first) < 2:
        return extra, None
    order = np.argsort(np.argsort(first))  # each viewpoint's rank by first appearance
    held = order[viewpoint.reshape(-1)] % every == 0
    pick = lambda mask: ExtraViews(np.asarray(extra.latents)[mask], rots[mask])  # noqa: E731
    return pick(~held), pick(held)


def _check_steps_and_rate(what: str, steps, learning_rate) -> None:
    if int(steps) != steps or steps < 0:
        raise ValueError(f"{what} `steps` must be an integer >= 0, got {steps}")
    if not (learning_rate > 0 and np.isfinite(learning_rate)):
        raise ValueError(f"{what} `learning_rate` must be a positive number, got {learning_rate}")


def check_config(config: AdaptConfig) -> None:
    """Raises ValueError for settings that cannot run, before any step."""
    _check_steps_and_rate("adaptation", config.steps, config.learning_rate)
    if config.splits < 1:
        raise ValueError(f"adaptation `splits` must be >= 1, got {config.splits}")
    if not 0 < config.held_out < 1:
        raise ValueError(f"adaptation `held_out` must be in (0, 1), got {config.held_out}")
    if config.extra_batch < 1:
        raise ValueError(f"adaptation `extra_batch` must be >= 1, got {config.extra_batch}")


def viewpoint_groups(ref_rotations) -> np.ndarray:
    """(G, s) int: the references (K, 3, 3) grouped by viewpoint, the rolled copies of one view in a row.
    Where viewpoints have different numbers of copies, every reference is its own group."""
    first = confidence.viewpoints(ref_rotations)
    groups = [np.flatnonzero(first == g) for g in np.unique(first)]
    if len({len(g) for g in groups}) != 1:
        return np.arange(len(first))[:, None]
    return np.stack(groups)


def make_optimizer(learning_rate: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(learning_rate, weight_decay=0.0))


def _held_out_latents(key, ref_latents, held, query_latents):
    """Latents (n, h, w, C) of the held-out views ``held`` (n,): each view half the time as itself
    (``ref_latents`` (K, h, w, C)) and half the time as one of its V copies (``query_latents`` (V, K, h, w, C)),
    by one draw in [0, 2V) per view, below V meaning itself. Measured against always a copy in
    RESULTS.md, "Session 40"."""
    copies = query_latents.shape[0]
    draw = jax.random.randint(key, held.shape, 0, 2 * copies)
    as_copy = query_latents[jnp.maximum(draw - copies, 0), held]
    return jnp.where((draw < copies)[:, None, None, None], ref_latents[held], as_copy)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _step(
    net,
    learning_rate,
    held_count,
    splits,
    params,
    opt_state,
    variables,
    ref_latents,
    ref_rotations,
    groups,
    key,
    query_latents=None,
    extra=None,
):
    """One AdamW step on the mean loss of ``splits`` random splits, each holding out ``held_count`` viewpoints
    (``groups`` (G, s) as viewpoint_groups), or predicting that many of ``extra`` (ExtraViews) where given;
    ``query_latents`` (V, K, h, w, C) or None: see :func:`adapt_params`."""

    def split_loss(params, key):
        tuned = {**variables, "params": params}
        if extra is not None:
            pick_key, rotation_key = jax.random.split(key)
            picked = jax.random.choice(pick_key, extra.latents.shape[0], (held_count,), replace=False)
            refs, queries = objective.augment_rotations(rotation_key, ref_rotations, extra.rotations[picked])
            return objective.object_loss(net, tuned, ref_latents, refs, extra.latents[picked], queries)[0]
        order_key, rotation_key = jax.random.split(key)
        order = groups[jax.random.permutation(order_key, groups.shape[0])]
        held, kept = order[:held_count].reshape(-1), order[held_count:].reshape(-1)
        refs, queries = objective.augment_rotations(rotation_key, ref_rotations[kept], ref_rotations[held])
        if query_latents is None:
            held_latents = ref_latents[held]
        else:  # drawn apart from the split's other keys
            held_latents = _held_out_latents(jax.random.fold_in(key, 1), ref_latents, held, query_latents)
        return objective.object_loss(net, tuned, ref_latents[kept], refs, held_latents, queries)[0]

    keys = jax.random.split(key, splits)
    loss, grads = jax.value_and_grad(lambda p: jnp.mean(jax.vmap(lambda k: split_loss(p, k))(keys)))(params)
    updates, opt_state = make_optimizer(learning_rate).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


def adapt_params(
    net,
    variables: dict,
    ref_latents,
    ref_rotations,
    config: AdaptConfig | None = None,
    query_latents=None,
    extra: ExtraViews | None = None,
):
    """The net's parameters after ``config.steps`` steps on one object's references: latents
    (K, h, w, C) and rotations (K, 3, 3). Returns ``(params, losses (steps,) numpy)``; ``variables``
    is left as it is. Deterministic for a given ``config.seed``; ``config`` None: :class:`AdaptConfig`'s defaults.

    ``query_latents`` (V, K, h, w, C): V query-like copies of every reference (on a background, cropped
    as a detector would: :func:`query_views`); each held-out view is then predicted, half the time from
    itself and half the time from one of its copies (drawn at random), while the kept references stay as
    they are. None: always from itself.

    ``extra`` (:class:`ExtraViews`): labelled views besides the references; each split then predicts
    ``config.extra_batch`` of them (all, where there are fewer), drawn at random, from every reference,
    and no reference is held out."""
    config = AdaptConfig() if config is None else config
    ref_rotations = np.asarray(ref_rotations, np.float32)
    check_config(config)
    if extra is not None:
        extra = _checked_extra(extra, ref_latents, query_latents)
    if query_latents is not None and (
        np.ndim(query_latents) != 5 or np.shape(query_latents)[1:] != np.shape(ref_latents)
    ):
        raise ValueError(
            f"adapt_params: `query_latents` must be (V, *ref_latents.shape) = (V, {np.shape(ref_latents)}), "
            f"got {np.shape(query_latents)}"
        )
    groups = viewpoint_groups(ref_rotations)
    groups = groups if config.all_copies else groups[:, :1]
    if config.steps and groups.shape[0] < 2 and extra is None:
        raise ValueError(
            f"adaptation holds out viewpoints: it needs references of at least 2 viewpoints, got {groups.shape[0]}"
        )
    if extra is not None:  # the extra views each split predicts
        held_count = min(config.extra_batch, extra.latents.shape[0])
    else:  # the viewpoints each split holds out
        held_count = min(max(1, int(round(config.held_out * groups.shape[0]))), groups.shape[0] - 1)
    params = variables["params"]
    opt_state = make_optimizer(config.learning_rate).init(params)
    latents, rots, groups = jnp.asarray(ref_latents, jnp.float32), jnp.asarray(ref_rotations), jnp.asarray(groups)
    copies = None if query_latents is None else jnp.asarray(query_latents, jnp.float32)
    key, losses = jax.random.key(config.seed), []
    for step in range(config.steps):
        params, opt_state, loss = _step(
            net,
            config.learning_rate,
            held_count,
            config.splits,
            params,
            opt_state,
            variables,
            latents,
            rots,
            groups,
            jax.random.fold_in(key, step),
            copies,
            extra,
        )
        losses.append(loss)
    return params, np.asarray(jax.device_get(losses), np.float32)


def _checked_extra(extra: ExtraViews, ref_latents, query_latents) -> ExtraViews:
    """``extra`` as float32 jax arrays, after checking it fits the references and the config."""
    if query_latents is not None:
        raise ValueError(
            "adapt_params: give `query_latents` or `extra`, not both (extra views replace held-out references)"
        )
    latents, rots = np.asarray(extra.latents), np.asarray(extra.rotations, np.float32)
    if latents.ndim != 4 or latents.shape[1:] != np.shape(ref_latents)[1:]:
        raise ValueError(
            f"adapt_params: extra latents must be (N, {', '.join(map(str, np.shape(ref_latents)[1:]))}) as the "
            f"references', got {latents.shape}"
        )
    if rots.shape != (latents.shape[0], 3, 3):
        raise ValueError(f"adapt_params: extra rotations must be ({latents.shape[0]}, 3, 3), got {rots.shape}")
    if latents.shape[0] < 1:
        raise ValueError("adapt_params: `extra` has no views")
    return ExtraViews(jnp.asarray(latents, jnp.float32), jnp.asarray(rots))


class SegmenterAdaptConfig(NamedTuple):
    """``steps`` AdamW steps at ``learning_rate`` (weight decay 1e-4, as in segmenter training), each on
    ``batch_size`` references drawn with a numpy Generator seeded by (``seed``, step)."""

    steps: int = 100
    learning_rate: float = 3e-4
    batch_size: int = 32
    seed: int = 0


def check_segmenter_config(config: SegmenterAdaptConfig) -> None:
    """Raises ValueError for settings that cannot run, before any step."""
    _check_steps_and_rate("segmenter adaptation", config.steps, config.learning_rate)
    if config.batch_size < 1:
        raise ValueError(f"segmenter adaptation `batch_size` must be >= 1, got {config.batch_size}")


@functools.lru_cache(maxsize=1)
def segmenter_views() -> tuple[augment.BackgroundSource, augment.Corruption]:
    """What :func:`adapt_segmenter` and :func:`query_views` put the references on:
    ``segmenter_objective.SHIPPED_BACKGROUNDS`` (photos loaded once a process) and
    ``segmenter_objective.SHIPPED_CORRUPTION``."""
    return segmenter_objective.SHIPPED_BACKGROUNDS.source(), segmenter_objective.SHIPPED_CORRUPTION


def _cut_out_views(caller: str, images, masks) -> tuple[np.ndarray, np.ndarray]:
    """uint8 images (K, S, S, 3) cut out by their masks (black outside) and the bool masks (K, S, S), or
    ValueError naming ``caller``."""
    images, masks = np.asarray(images), np.asarray(masks)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{caller}: `images` must be uint8 (K, S, S, 3), got {images.dtype} {images.shape}")
    if masks.shape != images.shape[:3]:
        raise ValueError(f"{caller}: `masks` must be (K, S, S) = {images.shape[:3]}, got {masks.shape}")
    masks = masks.astype(bool)
    if not masks.any(axis=(1, 2)).all():
        raise ValueError(f"{caller}: every reference's mask must hold some of the object; one is empty")
    return images * masks[..., None].astype(np.uint8), masks


def query_views(images, masks, copies: int, seed: int = 0) -> np.ndarray:
    """``copies`` query-like copies (V, K, S, S, 3) uint8 of references, images (K, S, S, 3) uint8 with
    their masks (K, S, S) bool: each cut out by its mask, put on a photo, cropped and corrupted as a
    detector would, as the shipped segmenter was trained (:func:`segmenter_views`). A numpy Generator
    seeded by (``seed``, 1) draws them."""
    if int(copies) != copies or copies < 1:
        raise ValueError(f"query_views: `copies` must be an integer >= 1, got {copies}")
    objects, masks = _cut_out_views("query_views", images, masks)
    source, corruption = segmenter_views()
    rng = np.random.default_rng([seed, 1])
    return np.stack([augment.corrupt_views(objects, masks, rng, corruption, source) for _ in range(int(copies))])


@functools.partial(jax.jit, static_argnums=(0, 1))
def _segmenter_step(widths, learning_rate, variables, opt_state, images, masks):
    optimizer = optax.adamw(learning_rate, weight_decay=1e-4)
    loss, grads = jax.value_and_grad(lambda v: segmenter_objective.loss_fn(widths, v, images, masks))(variables)
    updates, opt_state = optimizer.update(grads, opt_state, variables)
    return optax.apply_updates(variables, updates), opt_state, loss


def adapt_segmenter(seg: seg_lib.Segmenter, images, masks, config: SegmenterAdaptConfig | None = None):
    """``seg`` after ``config.steps`` steps on one object's labelled views (its references, and renders
    besides them): images (N, S, S, 3) uint8 and their masks (N, S, S) bool (the object's pixels). Returns
    ``(segmenter, losses (steps,) numpy)``; the segmenter keeps ``seg``'s settings. Deterministic for a given ``config.seed``."""
    config = SegmenterAdaptConfig() if config is None else config
    check_segmenter_config(config)
    objects, masks = _cut_out_views("adapt_segmenter", images, masks)
    source, corruption = segmenter_views()
    views = segmenter_objective.Views(objects, masks)
    widths, variables = tuple(seg.widths), seg.variables
    opt_state = optax.adamw(config.learning_rate, weight_decay=1e-4).init(variables)
    losses = []
    for step in range(config.steps):
        rng = np.random.default_rng([config.seed, step])
        batch, batch_masks = segmenter_objective.batch(views, rng, config.batch_size, corruption, source)
        variables, opt_state, loss = _segmenter_step(
            widths, config.learning_rate, variables, opt_state, batch, batch_masks
        )
        losses.append(loss)
    return seg._replace(variables=variables), np.asarray(jax.device_get(losses), np.float32)
