"""Know when not to trust a prediction: which score flags errors above 30 degrees, without
ground truth? Candidates (``effgrot_jax.confidence``): the angle from the prediction to the
nearest reference (raw, and in units of the references' spacing), attention entropy, and the
disagreement between the predictions of in-plane-rotated copies of the query.

    python experiments/trust_scores.py --checkpoint src/effgrot_jax/pretrained/cpu \
        --data ~/.cache/effgrot_jax/data/procedural_test --max-objects 20 [--calibration-objects 10]

Per object and K (FPS references, every other view a query) each query gets every score. The
threshold of each score is chosen on the first ``--calibration-objects`` objects (pooled over K:
the one maximising caught share minus wrongly-flagged share) and reported on the others: the
share of queries with error > 30 degrees that it flags (caught) and the share of the others
(error <= 30) that it flags too (wrongly flagged), with the threshold-free AUROC beside.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import common
from effgrot_jax import confidence, evaluate

NAME = "trust_scores"
BAD_DEG = 30.0
ROLL_ANGLES_DEG = (-20.0, -10.0, 10.0, 20.0)
SCORES = {
    "reference_gap": "angle to the nearest reference / reference spacing",
    "nearest_ref_deg": "angle to the nearest reference (deg)",
    "attention_entropy": "attention entropy / log K",
    "inplane_disagreement_deg": f"in-plane disagreement (deg, rolls {', '.join(f'{a:g}' for a in ROLL_ANGLES_DEG)})",
}


def object_scores(trained, encoder, obj, refs: list[int]) -> dict:
    """{K: {"error": (Q,), score name: (Q,)}} for one ObjectViews."""
    latents = common.encode(trained, encoder, obj.images)
    rolled = [common.encode(trained, encoder, evaluate.rotate_inplane(obj.images, obj.rotations, a)[0])
              for a in ROLL_ANGLES_DEG]
    out = {}
    for k in refs:
        ref_idx, query_idx = evaluate.split_references(obj.rotations, k)
        ref_rotations = obj.rotations[ref_idx]
        args = (trained, latents[ref_idx], ref_rotations)
        predicted, attention = common.predict_latents(*args, latents[query_idx])
        rolled_predictions = np.stack([common.predict_latents(*args, r[query_idx])[0] for r in rolled])
        out[k] = {
            "error": common.angle_deg(predicted, obj.rotations[query_idx]),
            "reference_gap": confidence.reference_gap(predicted, ref_rotations),
            "nearest_ref_deg": confidence.nearest_reference_angle_deg(predicted, ref_rotations),
            "attention_entropy": confidence.attention_entropy(attention),
            "inplane_disagreement_deg": confidence.inplane_disagreement_deg(predicted, rolled_predictions,
                                                                            ROLL_ANGLES_DEG),
        }
    return out


def cached_object_scores(cache, trained, encoder, obj, refs: list[int]) -> dict:
    """:func:`object_scores`, kept in ``cache/<object>_K<refs>.npz`` when ``cache`` is given."""
    path = None if cache is None else Path(cache) / f"{obj.name}_K{'-'.join(map(str, refs))}.npz"
    if path is not None and path.is_file():
        with np.load(path) as stored:
            return {k: {key.split("/", 1)[1]: stored[key] for key in stored.files if key.startswith(f"{k}/")}
                    for k in refs}
    scores = object_scores(trained, encoder, obj, refs)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, **{f"{k}/{key}": v for k, entry in scores.items() for key, v in entry.items()})
        tmp.replace(path)
    return scores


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


def pooled(per_object: dict, names, k=None) -> dict:
    """Concatenated arrays over ``names`` objects (and all K, or one)."""
    entries = [per_object[name][kk] for name in names for kk in per_object[name] if k is None or kk == k]
    return {key: np.concatenate([e[key] for e in entries]) for key in entries[0]}


def report(per_object: dict, calibration: list[str], held_out: list[str], refs: list[int]) -> tuple[str, dict]:
    calib = pooled(per_object, calibration)
    if not (calib["error"] > BAD_DEG).any():
        raise ValueError(f"the calibration objects have no query with error > {BAD_DEG:g} deg: use more objects")
    thresholds = {s: choose_threshold(calib[s], calib["error"] > BAD_DEG) for s in SCORES}
    rows = []
    for s, label in SCORES.items():
        for k in [None, *refs]:
            data = pooled(per_object, held_out, k)
            bad = data["error"] > BAD_DEG
            caught, wrong = flag_rates(data[s], bad, thresholds[s])
            rows.append([label, "all" if k is None else k, f"{thresholds[s]:.3g}", int(bad.sum()), len(bad),
                         caught, wrong, f"{auroc(data[s], bad):.3f}"])
    header = ["score", "K", "threshold", "queries > 30 deg", "queries", "caught (%)", "good flagged (%)", "AUROC"]
    return common.markdown_table(header, rows), thresholds


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    common.add_checkpoint_args(parser)
    common.add_output_args(parser)
    parser.add_argument("--calibration-objects", type=int, default=None,
                        help="objects the thresholds are chosen on (default: the first half)")
    parser.add_argument("--cache", default=None,
                        help="folder keeping each object's scores (reused by a rerun with the same --refs)")
    args = parser.parse_args(argv)
    refs = common.parse_counts(args.refs, "--refs")
    trained, encoder = common.load_checkpoint(args.checkpoint)
    objects = common.load_test_objects(args.data, args.split, evaluate.crop_size_of(trained), args.max_objects)
    n_calib = len(objects) // 2 if args.calibration_objects is None else args.calibration_objects
    if not 1 <= n_calib < len(objects):
        raise ValueError(f"`--calibration-objects` must be between 1 and {len(objects) - 1}, got {n_calib}")
    per_object = {}
    for number, obj in enumerate(objects):
        per_object[obj.name] = cached_object_scores(args.cache, trained, encoder, obj, refs)
        print(f"  [{number + 1}/{len(objects)}] {obj.name}", file=sys.stderr, flush=True)
    names = [obj.name for obj in objects]
    table, thresholds = report(per_object, names[:n_calib], names[n_calib:], refs)
    body = (f"Checkpoint `{args.checkpoint}` (step {trained.step}); `{args.data}` split `{args.split}`: thresholds chosen "
            f"on the first {n_calib} objects (pooled over K), reported on the other {len(names) - n_calib}. A query is "
            f"bad when its error exceeds {BAD_DEG:g} degrees; it is flagged when its score exceeds the threshold.\n\n"
            f"{table}")
    common.write_section(args.results, f"{NAME}_{Path(args.data).name}",
                         f"Which score flags errors above 30 degrees ({Path(args.data).name})", body,
                         common.command_line(NAME, argv))
    print(table)
    return {"thresholds": thresholds, "per_object": per_object}


if __name__ == "__main__":
    common.run_main(main)
