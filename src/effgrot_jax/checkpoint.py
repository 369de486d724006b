"""Checkpoints of training runs (orbax).

A workdir holds ``checkpoints/<step>/`` with two items: ``state`` (the whole train state:
step, params, optimiser state, latent_stats, rng) and ``metadata`` (JSON: the config, the encoder
name and fingerprint, the latent shape), so a copied checkpoint folder is self-contained.
``config.json`` and ``encoder.json`` beside the checkpoints describe the run for people.

A trained model for inference is ``effgrot_jax.predictor.load(workdir)``; the shippable format
(no optimiser state, no orbax) is ``Predictor.save`` (``python -m effgrot_jax.predictor export RUN OUT``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

CHECKPOINTS = "checkpoints"


def manager(workdir, keep: int | None = None) -> ocp.CheckpointManager:
    """A synchronous manager of ``workdir/checkpoints`` keeping the last ``keep`` (all if None)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(workdir).absolute() / CHECKPOINTS, options=options)


def save(mgr: ocp.CheckpointManager, step: int, state, metadata: dict) -> None:
    mgr.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), metadata=ocp.args.JsonSave(dict(metadata, step=step))
        ),
        force=True,
    )


def restore_state(mgr: ocp.CheckpointManager, step: int, target):
    """The state saved at ``step``, restored into the structure and shardings of ``target``."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    return mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]


def config_from_json(text_or_dict) -> ml_collections.ConfigDict:
    """Inverse of ``config.to_json()``; JSON lists (tuples in the config files) become tuples again."""
    data = json.loads(text_or_dict) if isinstance(text_or_dict, str) else text_or_dict

    def fix(x: Any):
        if isinstance(x, dict):
            return {k: fix(v) for k, v in x.items()}
        return tuple(fix(v) for v in x) if isinstance(x, list) else x

    return ml_collections.ConfigDict(fix(data))


def complete_steps(directory) -> list[int]:
    """Sorted steps of the complete checkpoints (those with their metadata) in ``directory``."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(
        int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit() and (p / "metadata").exists()
    )


def latest_step(workdir) -> int:
    """The step of the latest complete checkpoint of a training workdir (0 if none)."""
    return max(complete_steps(Path(workdir) / CHECKPOINTS), default=0)


def _resolve(path) -> tuple[Path, int]:
    """A workdir (latest checkpoint), its checkpoints folder, or one checkpoint folder -> (checkpoints dir, step)."""
    path = Path(path).absolute()
    if not path.exists():
        raise ValueError(f"`path` {path} does not exist")
    for directory in (path / CHECKPOINTS, path):
        steps = complete_steps(directory)
        if steps:
            return directory, steps[-1]
    if path.name.isdigit() and (path / "metadata").exists():
        return path.parent, int(path.name)
    raise ValueError(f"`path` {path} is neither a training workdir nor a checkpoint folder (no checkpoints found)")


def read(path) -> tuple[dict, dict]:
    """``(metadata, variables)`` of a workdir (its latest checkpoint) or a checkpoint folder.

    metadata: ``config`` (ConfigDict), ``encoder_name``, ``encoder_fingerprint``, ``step``;
    variables: ``{'params', 'latent_stats': {'mean', 'std'}}``.
    """
    directory, step = _resolve(path)
    mgr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True))
    restored = mgr.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), metadata=ocp.args.JsonRestore())
    )
    meta, state = restored["metadata"], restored["state"]
    variables = {
        "params": state["params"],
        "latent_stats": {k: np.asarray(v) for k, v in state["latent_stats"].items()},
    }
    return dict(meta, config=config_from_json(meta["config"]), step=int(meta["step"])), variables
