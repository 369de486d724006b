"""Test-time adaptation: the net fine-tuned on one object's own references when it is onboarded.

The K references a user onboards are labelled views of exactly the object the queries will show.
Each step holds out a share of them, predicts the held-out ones from the rest with the training
objective (:func:`objective.object_loss`, every rotation right-multiplied by one random rotation as
in training, :func:`objective.augment_rotations`), and takes an AdamW step. The encoder (and a
segmenter) stay frozen; only the net's parameters move, so the result is one set of parameters per
object. In-plane rolled copies of a view (inplane.py) are one viewpoint (:func:`confidence.viewpoints`):
adaptation sees every copy, the copies of a held-out view held out together, so no view is predicted
from its own rolled copy; the net then adapts on the same reference set it predicts from. Without
``all_copies`` it sees the first copy of each only (5x fewer tokens per step, and measured worse:
RESULTS.md, "Session 16").

    params = adapt.adapt_params(net, variables, ref_latents, ref_rotations, adapt.AdaptConfig(steps=100))

Measured on unseen objects in experiments/RESULTS.md ("Session 15: test-time adaptation"); ``Predictor.onboard``
applies it where the model's ``adapt_steps`` is above zero.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from effgrot_jax import confidence, objective


class AdaptConfig(NamedTuple):
    """``steps`` AdamW steps at ``learning_rate`` (gradients clipped to norm 1); each step averages
    ``splits`` random splits of the viewpoints, ``held_out`` of them (at least one) predicted from
    the others; ``seed`` draws the splits and the rotation augmentation; ``all_copies``: adapt on every
    in-plane rolled copy of a viewpoint (False: on the first only)."""

    steps: int = 100
    learning_rate: float = 3e-5
    splits: int = 4
    held_out: float = 0.25
    seed: int = 0
    all_copies: bool = True


def check_config(config: AdaptConfig) -> None:
    """Raises ValueError for settings that cannot run, before any step."""
    if int(config.steps) != config.steps or config.steps < 0:
        raise ValueError(f"adaptation `steps` must be an integer >= 0, got {config.steps}")
    if not (config.learning_rate > 0 and np.isfinite(config.learning_rate)):
        raise ValueError(f"adaptation `learning_rate` must be a positive number, got {config.learning_rate}")
    if config.splits < 1:
        raise ValueError(f"adaptation `splits` must be >= 1, got {config.splits}")
    if not 0 < config.held_out < 1:
        raise ValueError(f"adaptation `held_out` must be in (0, 1), got {config.held_out}")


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


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _step(
    net, learning_rate, held_groups, splits, params, opt_state, variables, ref_latents, ref_rotations, groups, key
):
    """One AdamW step on the mean loss of ``splits`` random splits; ``groups`` (G, s) as viewpoint_groups."""

    def split_loss(params, key):
        order_key, rotation_key = jax.random.split(key)
        order = groups[jax.random.permutation(order_key, groups.shape[0])]
        held, kept = order[:held_groups].reshape(-1), order[held_groups:].reshape(-1)
        refs, queries = objective.augment_rotations(rotation_key, ref_rotations[kept], ref_rotations[held])
        tuned = {**variables, "params": params}
        return objective.object_loss(net, tuned, ref_latents[kept], refs, ref_latents[held], queries)[0]

    keys = jax.random.split(key, splits)
    loss, grads = jax.value_and_grad(lambda p: jnp.mean(jax.vmap(lambda k: split_loss(p, k))(keys)))(params)
    updates, opt_state = make_optimizer(learning_rate).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


def adapt_params(net, variables: dict, ref_latents, ref_rotations, config: AdaptConfig | None = None):
    """The net's parameters after ``config.steps`` steps on one object's references: latents
    (K, h, w, C) and rotations (K, 3, 3). Returns ``(params, losses (steps,) numpy)``; ``variables``
    is left as it is. Deterministic for a given ``config.seed``; ``config`` None: :class:`AdaptConfig`'s defaults."""
    config = AdaptConfig() if config is None else config
    ref_rotations = np.asarray(ref_rotations, np.float32)
    check_config(config)
    groups = viewpoint_groups(ref_rotations)
    groups = groups if config.all_copies else groups[:, :1]
    if config.steps and groups.shape[0] < 2:
        raise ValueError(
            f"adaptation holds out viewpoints: it needs references of at least 2 viewpoints, got {groups.shape[0]}"
        )
    held_groups = max(1, int(round(config.held_out * groups.shape[0])))
    held_groups = min(held_groups, groups.shape[0] - 1)
    params = variables["params"]
    opt_state = make_optimizer(config.learning_rate).init(params)
    latents, rots, groups = jnp.asarray(ref_latents, jnp.float32), jnp.asarray(ref_rotations), jnp.asarray(groups)
    key, losses = jax.random.key(config.seed), []
    for step in range(config.steps):
        params, opt_state, loss = _step(
            net,
            config.learning_rate,
            held_groups,
            config.splits,
            params,
            opt_state,
            variables,
            latents,
            rots,
            groups,
            jax.random.fold_in(key, step),
        )
        losses.append(loss)
    return params, np.asarray(jax.device_get(losses), np.float32)
