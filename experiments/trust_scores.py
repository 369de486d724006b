"""Know when not to trust a prediction: which score flags errors above 30 degrees, without
ground truth? Candidates (``effgrot_jax.confidence``): the angle from the prediction to the
nearest reference (raw, and in units of the references' spacing), attention entropy, and (with
``--inplane``, five predictions a query) the disagreement between the predictions of
in-plane-rotated copies of the query.

    python experiments/trust_scores.py --checkpoint src/effgrot_jax/pretrained/cpu \
        --data ~/.cache/effgrot_jax/data/procedural_test --max-objects 20 [--inplane] [--cache DIR]

``--cache DIR`` keeps each object's scores, so a killed run resumes at the object; the folder holds one model's scores
(its digest in ``DIR/model.json``), and another model's run stops with an error.

``--data`` takes several folders, comma-separated: the thresholds are then chosen on the calibration
objects of all of them pooled (how ``pretrained/general``'s flag threshold was chosen, over the
tabletop and whole-sphere test sets) and reported per folder and pooled.

The references are onboarded as the model onboards them: by its estimate, and rolled in-plane where
its policy (or ``--inplane-aug``) rolls them, so the scores are those ``python -m effgrot_jax.predict``
flags by.

Conditions per object: ``fpsK``, K FPS references over all views, every other view a query (the
evaluation protocol), for each K in ``--refs``; ``holeK`` (``--hole K``, 0 to skip): K FPS
references among the views seen from outside an azimuth wedge of ``HOLE_DEG`` degrees, so the
wedge's queries lie outside the references' coverage (the paper's Figure 4 D failure). The
threshold of each score is chosen on the first ``--calibration-objects`` objects of each folder, pooled over
the conditions (the one maximising caught share minus wrongly-flagged share), and reported on the
others: the share of queries with error > 30 degrees it flags (caught) and the share of the others
it flags too (good flagged), with the threshold-free AUROC beside. The model's own flag
(``confidence.FLAG_SCORE`` above its ``flag_threshold``, what ``predict`` flags by) is reported too.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import common
import numpy as np

from effgrot_jax import confidence, files, inplane, protocol, rotations, viz

NAME = "trust_scores"
BAD_DEG = 30.0
HOLE_DEG = 90.0
CACHE_VERSION = 5  # bump when the scores computed per object change
ROLL_ANGLES_DEG = (-20.0, -10.0, 10.0, 20.0)
SCORES = {
    "reference_gap": "angle to the nearest reference / reference spacing",
    "nearest_ref_deg": "angle to the nearest reference (deg)",
    "attention_entropy": "attention entropy / log K",
    "attention_spread_deg": "attention-weighted angle to the referenced viewpoints (deg)",
    "inplane_disagreement_deg": f"in-plane disagreement (deg, rolls {', '.join(f'{a:g}' for a in ROLL_ANGLES_DEG)})",
}


def hole_split(view_rotations: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """References by FPS among the views seen from outside the azimuth wedge [0, HOLE_DEG) about
    z; every other view is a query."""
    azimuth, _ = viz.azimuth_elevation(viz.viewpoints(view_rotations))
    outside = np.flatnonzero(azimuth % 360.0 >= HOLE_DEG)
    ref_idx = outside[rotations.farthest_point_sampling(view_rotations[outside], k)]
    return ref_idx, np.setdiff1d(np.arange(len(view_rotations)), ref_idx)


def conditions(view_rotations: np.ndarray, refs: list[int], hole: int) -> dict:
    """{label: (reference indices, query indices)}."""
    out = {f"fps{k}": protocol.split_references(view_rotations, k) for k in refs}
    if hole:
        out[f"hole{hole}"] = hole_split(view_rotations, hole)
    return out


def object_scores(trained, obj, refs: list[int], hole: int, with_inplane: bool, inplane_aug: str | None = None) -> dict:
    """{condition: {"error": (Q,), score name: (Q,)}} for one ObjectViews, the references onboarded as
    the model does (its estimate; ``inplane_aug``, None: its in-plane policy, may roll them)."""
    latents = trained.encode(obj.images)
    query_latents = trained.encode_queries(obj.images) if trained.encodes_queries_apart else latents
    rolled = (
        [trained.encode_queries(inplane.rotate_inplane(obj.images, obj.rotations, a)[0]) for a in ROLL_ANGLES_DEG]
        if with_inplane
        else []
    )
    out = {}
    for label, (ref_idx, query_idx) in conditions(obj.rotations, refs, hole).items():
        ref_latents, ref_rotations = protocol.reference_latents(trained, obj, latents, ref_idx, inplane_aug)
        args = (trained, ref_latents, ref_rotations)
        predicted, attention = common.predict_latents(*args, query_latents[query_idx])
        out[label] = {
            "error": common.angle_deg(predicted, obj.rotations[query_idx]),
            **confidence.scores(predicted, attention, ref_rotations),
        }
        if with_inplane:
            rolled_predictions = np.stack([common.predict_latents(*args, r[query_idx])[0] for r in rolled])
            out[label]["inplane_disagreement_deg"] = confidence.inplane_disagreement_deg(
                predicted, rolled_predictions, ROLL_ANGLES_DEG
            )
    return out


def adaptation_key(trained) -> str:
    """The test-time adaptation the scores were computed with, for the cache's file names."""
    return f"adapt{trained.adapt_steps}-{trained.adapt_learning_rate:g}" if trained.adapt_steps else "adapt0"


def cached_object_scores(
    cache, trained, obj, refs: list[int], hole: int, with_inplane: bool, inplane_aug: str | None = None
) -> dict:
    """:func:`object_scores`, kept in ``cache/<object>_<settings>.npz`` when ``cache`` (a folder per
    data folder) is given."""
    settings = f"K{'-'.join(map(str, refs))}_hole{hole}" + ("_inplane" if with_inplane else "")
    settings += (
        f"_{trained.estimate}_refs-{trained.inplane_policy(inplane_aug)}_{adaptation_key(trained)}_v{CACHE_VERSION}"
    )
    path = None if cache is None else Path(cache) / f"{obj.name}_{settings}.npz"
    if path is not None and path.is_file():
        with np.load(path) as stored:
            scores = {}
            for key in stored.files:
                label, name = key.split("/", 1)
                scores.setdefault(label, {})[name] = stored[key]
            return scores
    scores = object_scores(trained, obj, refs, hole, with_inplane, inplane_aug)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, **{f"{label}/{name}": v for label, entry in scores.items() for name, v in entry.items()})
        tmp.replace(path)
    return scores


def claim_cache(cache: Path, trained, checkpoint: str) -> None:
    """Ties ``--cache`` to one model: its first run writes the model's digest (:func:`common.model_digest`)
    into ``cache/model.json``; a run of another model stops before scoring anything (the cache's file names
    carry the settings, not the model, so its scores would be read back as this model's)."""
    digest = common.model_digest(trained)
    claim = cache / "model.json"
    if claim.is_file():
        held = json.loads(claim.read_text())
        if held["model"] != digest:
            raise ValueError(
                f"`--cache` {cache} holds the scores of another model ({held.get('checkpoint')}, digest "
                f"{held['model'][:12]}), not of {checkpoint} (digest {digest[:12]}): give this model a cache folder of its own"
            )
        return
    cache.mkdir(parents=True, exist_ok=True)
    files.write_text_atomic(claim, json.dumps({"model": digest, "checkpoint": str(Path(checkpoint).resolve())}))


def auroc(scores: np.ndarray, bad: np.ndarray) -> float:
    """Probability that a bad query scores above a good one (ties count half): Mann-Whitney U."""
    from scipy.stats import rankdata

    n_bad, n_good = int(bad.sum()), int((~bad).sum())
    if n_bad == 0 or n_good == 0:
        return float("nan")
    ranks = rankdata(scores)  # 1-based, ties averaged
    return float((ranks[bad].sum() - n_bad * (n_bad + 1) / 2.0) / (n_bad * n_good))


def flag_rates(scores: np.ndarray, bad: np.ndarray, threshold: float) -> tuple[float, float]:
    """(percent of bad queries flagged, percent of good queries flagged) by ``scores > threshold``."""
    flagged = scores > threshold
    caught = 100.0 * flagged[bad].mean() if bad.any() else float("nan")
    wrong = 100.0 * flagged[~bad].mean() if (~bad).any() else float("nan")
    return float(caught), float(wrong)


def choose_threshold(scores: np.ndarray, bad: np.ndarray) -> float:
    """The threshold (between observed scores) maximising caught share minus wrongly-flagged share."""
    values = np.unique(scores)
    candidates = np.concatenate([[values[0] - 1.0], (values[1:] + values[:-1]) / 2.0])
    gains = [np.subtract(*flag_rates(scores, bad, c)) for c in candidates]
    return float(candidates[int(np.argmax(gains))])


def pooled(per_object: dict, names, label=None) -> dict:
    """Arrays concatenated over the ``names`` objects and every condition (or only ``label``)."""
    entries = [per_object[name][c] for name in names for c in per_object[name] if label is None or c == label]
    return {key: np.concatenate([e[key] for e in entries]) for key in entries[0]}


def report(per_object: dict, calibration: list[str], held_out: dict, flag_threshold: float) -> tuple[str, dict]:
    """The table and the thresholds chosen on the ``calibration`` objects, rated on ``held_out``
    ({data folder name: object keys}; with several folders, each is rated and all of them pooled)."""
    calib = pooled(per_object, calibration)
    if not (calib["error"] > BAD_DEG).any():
        raise ValueError(f"the calibration objects have no query with error > {BAD_DEG:g} deg: use more objects")
    names = [s for s in SCORES if s in calib]
    thresholds = {s: choose_threshold(calib[s], calib["error"] > BAD_DEG) for s in names}
    first = next(iter(held_out.values()))[0]
    labels = list(per_object[first])
    groups = dict(held_out)
    if len(held_out) > 1:
        groups["all data"] = [key for keys in held_out.values() for key in keys]
    rated = [(s, SCORES[s], thresholds[s]) for s in names]
    # What python -m effgrot_jax.predict flags by, beside the threshold these objects would choose.
    rated += [(confidence.FLAG_SCORE, f"{SCORES[confidence.FLAG_SCORE]}, the model's flag", flag_threshold)]
    rows = []
    for s, title, threshold in rated:
        for group, keys in groups.items():
            for label in [None, *labels] if group in held_out else [None]:
                data = pooled(per_object, keys, label)
                bad = data["error"] > BAD_DEG
                caught, wrong = flag_rates(data[s], bad, threshold)
                condition = label or "all"
                rows.append(
                    [
                        title,
                        condition if len(held_out) == 1 else f"{group}: {condition}",
                        f"{threshold:.3g}",
                        int(bad.sum()),
                        len(bad),
                        caught,
                        wrong,
                        f"{auroc(data[s], bad):.3f}",
                    ]
                )
    header = [
        "score",
        "condition",
        "threshold",
        "queries > 30 deg",
        "queries",
        "caught (%)",
        "good flagged (%)",
        "AUROC",
    ]
    return common.markdown_table(header, rows), thresholds


def data_folders(data: str) -> list[Path]:
    """The comma-separated ``--data`` folders; their names must differ (they key objects and caches)."""
    folders = [Path(d).expanduser() for d in data.split(",") if d]
    names = [f.name for f in folders]
    if not folders or len(set(names)) != len(names):
        raise ValueError(f"`--data` needs one or more folders with distinct names, got {data!r}")
    missing = [str(f) for f in folders if not f.is_dir()]
    if missing:
        raise ValueError(f"`--data` folder(s) {', '.join(missing)} do not exist")
    return folders


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_checkpoint_args(parser)
    common.add_output_args(parser)
    parser.add_argument("--hole", type=int, default=32, help="references of the coverage-hole condition (0: none)")
    parser.add_argument("--inplane", action="store_true", help="also the in-plane disagreement (5x the predictions)")
    parser.add_argument(
        "--calibration-objects",
        type=int,
        default=None,
        help="objects of each --data folder the thresholds are chosen on (default: the first half)",
    )
    parser.add_argument(
        "--cache",
        default=None,
        help="folder keeping one model's scores of each object (a subfolder per --data folder), reused by a rerun",
    )
    inplane.add_policy_argument(parser)
    args = parser.parse_args(argv)
    refs = common.parse_counts(args.refs, "--refs")
    folders = data_folders(args.data)
    trained = common.load_checkpoint(args.checkpoint)
    # Every folder is loaded and checked before any object is scored.
    loaded = [common.load_test_objects(str(f), args.split, trained.crop_size, args.max_objects) for f in folders]
    n_calib = {}
    for folder, objects in zip(folders, loaded):
        n_calib[folder] = len(objects) // 2 if args.calibration_objects is None else args.calibration_objects
        if not 1 <= n_calib[folder] < len(objects):
            raise ValueError(
                f"`--calibration-objects` must be between 1 and {len(objects) - 1} for {folder}, got {n_calib[folder]}"
            )
    if args.cache is not None:
        claim_cache(Path(args.cache), trained, args.checkpoint)
    per_object, calibration, held_out = {}, [], {}
    for folder, objects in zip(folders, loaded):
        cache = None if args.cache is None else Path(args.cache) / folder.name
        keys = []
        for number, obj in enumerate(objects):
            key = f"{folder.name}/{obj.name}"
            per_object[key] = cached_object_scores(cache, trained, obj, refs, args.hole, args.inplane, args.inplane_aug)
            keys.append(key)
            print(f"  [{number + 1}/{len(objects)}] {key}", file=sys.stderr, flush=True)
        calibration += keys[: n_calib[folder]]
        held_out[folder.name] = keys[n_calib[folder] :]
    table, thresholds = report(per_object, calibration, held_out, trained.flag_threshold)
    n_held = sum(map(len, held_out.values()))
    data_names = ", ".join(f"`{f.name}`" for f in folders)
    body = (
        f"Checkpoint `{args.checkpoint}` (step {trained.step}, estimate `{trained.estimate}`, in-plane policy "
        f"`{trained.inplane_policy(args.inplane_aug)}`); {data_names} split `{args.split}`: thresholds chosen "
        f"on the first {len(calibration)} objects ({'the first half' if args.calibration_objects is None else args.calibration_objects} "
        f"of each folder, pooled over folders and conditions), reported on the other {n_held}. "
        f"A query is bad when its error exceeds {BAD_DEG:g} degrees and flagged when its score exceeds the "
        f"threshold. Conditions: `fpsK` K FPS references over all views; `holeK` K FPS references from outside a "
        f"{HOLE_DEG:g}-degree azimuth wedge (queries everywhere).\n\n{table}"
    )
    data_label = "+".join(f.name for f in folders)
    section = f"{NAME}_{Path(args.checkpoint).name}_{data_label}" + ("_inplane" if args.inplane else "")
    common.write_section(
        args.results,
        section,
        f"Which score flags errors above 30 degrees ({Path(args.checkpoint).name}, {data_label.replace('+', ', ')})",
        body,
        common.command_line(NAME, argv),
    )
    print(table)
    return {"thresholds": thresholds, "per_object": per_object}


if __name__ == "__main__":
    common.run_main(main)
