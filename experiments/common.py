"""Shared code of the experiment scripts: RESULTS.md sections, checkpoints and test data, short
training runs that are reused once finished, rendering chosen viewpoints, and model predictions.

Scripts import this as ``import common`` (Python puts the script's folder on ``sys.path``).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import hashlib
import importlib
import json
import os
import re
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from data_gen import api as data_gen_api
from effgrot_jax import checkpoint, datasets, model, predictor, protocol, rotations, train
from effgrot_jax.datasets import renders
from effgrot_jax.validation import parse_counts

EXPERIMENTS = Path(__file__).resolve().parent
DEFAULT_RESULTS = EXPERIMENTS / "RESULTS.md"
DEFAULT_FIGURES = EXPERIMENTS / "figures"
BASE_CONFIGS = ("cpu", "tiny")
UNSEEN_STREAM = 0xE5E7  # seeds the figures' objects apart from data_gen's (seed, object) streams
RESULTS_HEADER = (
    "# Results of the experiment scripts\n\n"
    "Each section below is written by the script it names (see experiments/README.md), with the exact\n"
    'command and the date of the run. Sections still marked "not run yet" hold no numbers.\n'
)


# ----------------------------------------------------------------------------- RESULTS.md


def markers(name: str) -> tuple[str, str]:
    return f"<!-- begin {name} -->", f"<!-- end {name} -->"


def command_line(script: str, argv: Sequence[str]) -> str:
    """The command that reproduces this run, as typed from the repository root."""
    return " ".join(["python", f"experiments/{script}.py", *map(shlex.quote, argv)])


def write_section(results_path, name: str, title: str, body: str, command: str) -> Path:
    """Writes (or rewrites) section ``name`` of ``results_path``, leaving every other byte alone.

    A section lies between ``<!-- begin NAME -->`` and ``<!-- end NAME -->``; a missing one is
    appended, a missing file is created with the header.
    """
    path = Path(results_path)
    begin, end = markers(name)
    section = (
        f"{begin}\n## {title}\n\nCommand: `{command}`\n\nDate: {datetime.date.today().isoformat()}\n\n"
        f"{body.strip()}\n{end}"
    )
    text = path.read_text() if path.exists() else RESULTS_HEADER
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    if pattern.search(text):
        text = pattern.sub(lambda _: section, text, count=1)
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def read_section(results_path, name: str) -> str:
    """The text between the markers of section ``name`` (ValueError if absent)."""
    begin, end = markers(name)
    match = re.search(re.escape(begin) + r"(.*?)" + re.escape(end), Path(results_path).read_text(), re.DOTALL)
    if match is None:
        raise ValueError(f"section {name!r} not found in {results_path}")
    return match.group(1)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A GitHub markdown table; floats with one decimal."""
    cell = lambda x: f"{x:.1f}" if isinstance(x, float) else str(x)  # noqa: E731
    lines = ["| " + " | ".join(map(cell, header)) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(map(cell, row)) + " |" for row in rows]
    return "\n".join(lines)


def parse_markdown_tables(text: str) -> list[list[list[str]]]:
    """Every markdown table in ``text`` as rows of cells (header first, the ``---`` line dropped)."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= {"-", ":"} for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def save_figure(fig, path: Path) -> None:
    """Writes a matplotlib figure as a PNG at ``path`` (folders made as needed) and closes it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def figure_markdown(figure: Path, results_path, caption: str) -> str:
    """An image link to ``figure`` relative to the RESULTS.md that shows it."""
    relative = os.path.relpath(Path(figure).resolve(), Path(results_path).resolve().parent)
    return f"![{caption}]({Path(relative).as_posix()})"


def add_output_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", default=str(DEFAULT_RESULTS), help="the RESULTS.md to write the section into")
    parser.add_argument("--figures", default=str(DEFAULT_FIGURES), help="folder for the PNG figures")


def run_main(main) -> None:
    """Runs a script's ``main(argv)``, turning ValueErrors into a one-line error and exit code 2."""
    try:
        main(sys.argv[1:])
    except ValueError as error:
        sys.exit(f"error: {error}")


# ----------------------------------------------------------------------------- checkpoints and data


def load_checkpoint(path, estimate: str | None = None) -> predictor.Predictor:
    """The predictor of a shipped folder, a workdir or a checkpoint folder; ``estimate`` (estimates.py)
    overrides the one it was saved with."""
    if not Path(path).exists():
        raise ValueError(f"`--checkpoint` {path} does not exist")
    loaded = predictor.load(path)
    return loaded if estimate is None else loaded.with_estimate(estimate)


def model_digest(bundle: predictor.Predictor) -> str:
    """SHA-256 of what the model computes with: its net's fields and variables and its image encoder's
    fingerprint (encoder weights, segmenter and its settings; the queries' too where they differ).
    The same files anywhere give the same digest."""
    digest = hashlib.sha256(json.dumps(model.net_fields(bundle.net), sort_keys=True).encode())
    digest.update(bundle.image_encoder.fingerprint.encode())
    if bundle.encodes_queries_apart:
        digest.update(bundle.query_encoder.fingerprint.encode())
    for leaf in jax.tree.leaves(bundle.variables):
        digest.update(np.asarray(leaf).tobytes())
    return digest.hexdigest()


def load_test_objects(data: str, split: str, crop_size: int, max_objects: int | None) -> tuple:
    """The first ``max_objects`` objects (all if None) of a data_gen folder's split, as ObjectViews
    (loaded once a process, and again where the folder's models_info.json, its symmetries, changed)."""
    if max_objects is not None and max_objects < 1:
        raise ValueError(f"`--max-objects` must be >= 1, got {max_objects}")
    info = Path(data) / renders.MODELS_INFO
    stamp = (info.stat().st_mtime_ns, info.stat().st_size) if info.is_file() else None
    return _load_test_objects(data, split, crop_size, max_objects, stamp)


@functools.lru_cache(maxsize=4)
def _load_test_objects(data: str, split: str, crop_size: int, max_objects: int | None, _symmetries_stamp) -> tuple:
    return tuple(datasets.load("renders", data, split=split, crop_size=crop_size)[:max_objects])


def evaluate_checkpoint(args):
    """``(predictor, per-query errors {K: {object: {method: (Q,)}}})`` for ``args.checkpoint``,
    ``args.data``, ``args.split``, ``args.refs``, ``args.max_objects``."""
    refs = parse_counts(args.refs, "--refs")
    trained = load_checkpoint(args.checkpoint)
    objects = load_test_objects(args.data, args.split, trained.crop_size, args.max_objects)
    errors = protocol.per_query_errors(trained, objects, refs, getattr(args, "inplane_aug", None), progress=True)
    return trained, errors


def add_checkpoint_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="training workdir (latest checkpoint) or checkpoint folder")
    parser.add_argument("--data", required=True, help="data_gen folder with the evaluation objects")
    parser.add_argument("--split", default="test")
    parser.add_argument("--refs", default="16,32,64", help="comma-separated reference counts")
    parser.add_argument("--max-objects", type=int, default=None, help="evaluate only the first N objects")


# ----------------------------------------------------------------------------- training runs


class RunSpec(NamedTuple):
    """A short training run: its folder name under ``--runs`` and its config overrides (dotted keys)."""

    name: str
    overrides: dict


def run_spec(train_refs: Sequence[int], rotation_augmentation: bool = True, encoder: str | None = None) -> RunSpec:
    """Named so that equal settings share one run folder across the ablation scripts."""
    name = "ablation_refs" + "-".join(str(k) for k in train_refs)
    overrides = {"train.num_refs": tuple(int(k) for k in train_refs)}
    if not rotation_augmentation:
        name += "_noaug"
        overrides["train.rotation_augmentation"] = False
    if encoder is not None:
        name += f"_{encoder}"
        overrides["encoder.name"] = encoder
    return RunSpec(name, overrides)


def experiment_config(base: str, data: str, steps: int, overrides: dict):
    """``configs/<base>.py`` trained for ``steps`` on ``data``, with ``overrides`` applied."""
    if base not in BASE_CONFIGS:
        raise ValueError(f"`--base-config` must be one of {BASE_CONFIGS}, got {base!r}")
    if steps < 1:
        raise ValueError(f"`--steps` must be >= 1, got {steps}")
    config = importlib.import_module(f"effgrot_jax.configs.{base}").get_config()
    config.train.num_steps = steps
    # A short run keeps the recipe's warmup, but never spends most of its steps warming up.
    config.optimizer.warmup_steps = min(config.optimizer.warmup_steps, steps // 10)
    config.data.path = str(Path(data).resolve())
    config.update_from_flattened_dict(overrides)
    return config


def _flatten(tree: dict, prefix: str = "") -> dict:
    """Nested dicts -> ``{"a.b": leaf}``."""
    flat = {}
    for key, value in tree.items():
        flat.update(_flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return flat


def train_or_reuse(config, workdir) -> Path:
    """Trains the run in ``workdir`` (resuming a partial one); a finished run is reused as is.

    Raises ValueError if ``workdir`` holds a run of another config.
    """
    workdir = Path(workdir)
    stored_file = workdir / "config.json"
    if stored_file.exists():
        stored, wanted = (_flatten(json.loads(text)) for text in (stored_file.read_text(), config.to_json()))
        differing = sorted(key for key in set(stored) | set(wanted) if stored.get(key) != wanted.get(key))
        if differing:
            raise ValueError(
                f"{workdir} holds a run with another config (differs in {', '.join(differing)}); "
                "delete it or pass another --runs folder"
            )
    if checkpoint.latest_step(workdir) >= config.train.num_steps:
        print(f"reusing the finished run {workdir}", file=sys.stderr)
        return workdir
    print(f"training {workdir} ({config.train.num_steps} steps)", file=sys.stderr)
    train.train_and_evaluate(config, workdir)
    return workdir


def train_and_evaluate_run(args, spec: RunSpec) -> dict:
    """Trains or reuses run ``spec`` (``args``: base_config, data, steps, runs; folder
    ``runs/<spec.name>_s<steps>``) and evaluates it on
    ``args.test_data`` (split test, first ``args.max_objects``) at ``args.test_refs``.

    Returns ``protocol.evaluate_objects`` output plus ``workdir`` and ``step``.
    """
    config = experiment_config(args.base_config, args.data, args.steps, spec.overrides)
    workdir = train_or_reuse(config, Path(args.runs) / f"{spec.name}_s{args.steps}")
    trained = load_checkpoint(workdir)
    objects = load_test_objects(args.test_data, "test", trained.crop_size, args.max_objects)
    results = protocol.evaluate_objects(trained, objects, parse_counts(args.test_refs, "--test-refs"))
    return {**results, "workdir": str(workdir), "step": trained.step}


def add_run_args(parser: argparse.ArgumentParser, default_steps: int = 3000) -> None:
    parser.add_argument("--data", required=True, help="data_gen folder with train/val splits")
    parser.add_argument("--test-data", required=True, help="data_gen folder with the test split")
    parser.add_argument("--steps", type=int, default=default_steps, help="training steps of every run (same budget)")
    parser.add_argument("--base-config", default="cpu", help=f"config the runs derive from: {', '.join(BASE_CONFIGS)}")
    parser.add_argument("--runs", default="runs", help="folder of the run workdirs (ablation_*)")
    parser.add_argument("--test-refs", default="16,32,64", help="test-time reference counts")
    parser.add_argument("--max-objects", type=int, default=None, help="evaluate only the first N test objects")


def check_run_args(args) -> None:
    for name in ("data", "test_data"):
        if not Path(getattr(args, name)).is_dir():
            raise ValueError(f"`--{name.replace('_', '-')}` {getattr(args, name)} is not a directory")
    parse_counts(args.test_refs, "--test-refs")
    if args.base_config not in BASE_CONFIGS:
        raise ValueError(f"`--base-config` must be one of {BASE_CONFIGS}, got {args.base_config!r}")


def acc15_row(label: str, results: dict, method: str = "model") -> list:
    """``[label, Acc@15 at each K..., median error at each K...]`` of ``evaluate_objects`` output."""
    entries = results["refs"].values()
    return [label, *(e[method]["acc15"] for e in entries), *(e[method]["median_err"] for e in entries)]


def acc15_header(first: str, results: dict) -> list[str]:
    ks = list(results["refs"])
    return [first, *(f"Acc@15, K={k}" for k in ks), *(f"median err (deg), K={k}" for k in ks)]


# ----------------------------------------------------------------------------- rendering chosen views


def unseen_objects(count: int, seed: int = 0) -> list:
    """``count`` procedural objects (lists of Part) from streams no data_gen render uses."""
    return [data_gen_api.procedural_object(np.random.default_rng([seed, UNSEEN_STREAM, i])) for i in range(count)]


class Views(NamedTuple):
    images: np.ndarray  # (V, S, S, 3) uint8 on black
    rotations: np.ndarray  # (V, 3, 3) float32


def render_at(geometry, azimuth_deg, elevation_deg, crop_size: int, rng: np.random.Generator) -> Views:
    """Renders ``geometry`` (data_gen procedural parts) at these azimuths/elevations (V,) and crops
    each view as data_gen does (its camera distance, intrinsics, random lighting and crop box)."""
    R, t = data_gen_api.look_at_views(azimuth_deg, elevation_deg)
    crops = data_gen_api.render_crops(geometry, R, t, crop_size, rng)
    return Views(np.ascontiguousarray(crops[..., :3]), R.astype(np.float32))


# ----------------------------------------------------------------------------- predictions


def predict_latents(trained, ref_latents, ref_rotations, query_latents) -> tuple[np.ndarray, np.ndarray]:
    """Model rotations (Q, 3, 3) and last-layer attention over the references (Q, K), from latents."""
    onboarded = trained.onboard_latents(ref_latents, np.asarray(ref_rotations, np.float32))
    return trained.predict_latents(onboarded, query_latents, return_attention=True)


def predict(trained, ref_views: Views, query_images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model rotations (Q, 3, 3) and last-layer attention over the references (Q, K), from images."""
    return predict_latents(
        trained, trained.encode(ref_views.images), ref_views.rotations, trained.encode_queries(query_images)
    )


def angle_deg(R1, R2) -> np.ndarray:
    """Geodesic angles (degrees) between broadcast rotations (..., 3, 3), float64."""
    return np.asarray(rotations.geodesic_angle_deg(np.asarray(R1, np.float32), np.asarray(R2, np.float32)), np.float64)
