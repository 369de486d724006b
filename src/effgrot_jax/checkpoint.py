"""Checkpoints of training runs (orbax) and loading a trained model for inference.

A workdir holds ``checkpoints/<step>/`` with two items: ``state`` (the whole train state:
step, params, optimiser state, latent_stats, rng) and ``metadata`` (JSON: the config, the encoder
name and fingerprint, the latent shape), so a copied checkpoint folder is self-contained.
``config.json`` and ``encoder.json`` beside the checkpoints describe the run for people.

An *inference export* (``export_inference``; ``python -m effgrot_jax.checkpoint export RUN OUT``)
is a folder with ``variables.safetensors`` (params and latent_stats, flattened with ``/``) and
``model.json`` (the metadata): no optimiser state, readable without orbax, small enough to ship.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import safetensors.numpy
from flax import traverse_util

from effgrot_jax import model

CHECKPOINTS = "checkpoints"
EXPORT_VARIABLES, EXPORT_METADATA = "variables.safetensors", "model.json"


class Trained(NamedTuple):
    config: ml_collections.ConfigDict
    net: model.EffGRot
    variables: dict  # {'params', 'latent_stats': {'mean', 'std'}}
    encoder_name: str
    encoder_fingerprint: str
    step: int


def manager(workdir, keep: int | None = None) -> ocp.CheckpointManager:
    """A synchronous manager of ``workdir/checkpoints`` keeping the last ``keep`` (all if None)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(workdir).absolute() / CHECKPOINTS, options=options)


def save(mgr: ocp.CheckpointManager, step: int, state, metadata: dict) -> None:
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           metadata=ocp.args.JsonSave(dict(metadata, step=step))), force=True)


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


def _resolve(path) -> tuple[Path, int]:
    """A workdir (latest checkpoint), its checkpoints folder, or one checkpoint folder -> (checkpoints dir, step)."""
    path = Path(path).absolute()
    if not path.exists():
        raise ValueError(f"`path` {path} does not exist")
    for directory in (path / CHECKPOINTS, path):
        steps = sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()
                       and (p / "metadata").exists()) if directory.is_dir() else []
        if steps:
            return directory, steps[-1]
    if path.name.isdigit() and (path / "metadata").exists():
        return path.parent, int(path.name)
    raise ValueError(f"`path` {path} is neither a training workdir nor a checkpoint folder (no checkpoints found)")


def load_trained(path) -> Trained:
    """The trained net and variables from a workdir (its latest checkpoint), a checkpoint folder
    or an inference export."""
    if (Path(path) / EXPORT_METADATA).is_file():
        return _load_export(Path(path))
    directory, step = _resolve(path)
    mgr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True))
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                         metadata=ocp.args.JsonRestore()))
    meta, state = restored["metadata"], restored["state"]
    config = config_from_json(meta["config"])
    variables = {"params": state["params"],
                 "latent_stats": {k: np.asarray(v) for k, v in state["latent_stats"].items()}}
    return Trained(config, model.net_from_config(config.model), variables, meta["encoder_name"],
                   meta["encoder_fingerprint"], int(meta["step"]))


def export_inference(trained: Trained, out) -> Path:
    """Writes ``trained`` as an inference export folder ``out`` (atomic: temp files, then rename)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    flat = {k: np.asarray(v, np.float32) for k, v in traverse_util.flatten_dict(trained.variables, sep="/").items()}
    metadata = {"config": trained.config.to_json(), "encoder_name": trained.encoder_name,
                "encoder_fingerprint": trained.encoder_fingerprint, "step": trained.step}
    for name, write in ((EXPORT_VARIABLES, lambda p: safetensors.numpy.save_file(flat, str(p))),
                        (EXPORT_METADATA, lambda p: p.write_text(json.dumps(metadata, indent=1)))):
        tmp = out / f".{name}.tmp"
        write(tmp)
        os.replace(tmp, out / name)
    return out


def _load_export(path: Path) -> Trained:
    meta = json.loads((path / EXPORT_METADATA).read_text())
    flat = safetensors.numpy.load_file(str(path / EXPORT_VARIABLES))
    variables = traverse_util.unflatten_dict(flat, sep="/")
    config = config_from_json(meta["config"])
    return Trained(config, model.net_from_config(config.model), variables, meta["encoder_name"],
                   meta["encoder_fingerprint"], int(meta["step"]))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.checkpoint", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="write an inference export (params + latent stats + config) of a run")
    export.add_argument("run", help="training workdir or checkpoint folder")
    export.add_argument("out", help="output folder")
    args = parser.parse_args(argv)
    trained = load_trained(args.run)
    print(f"exported step {trained.step} of {args.run} -> {export_inference(trained, args.out)}")


if __name__ == "__main__":
    main()
