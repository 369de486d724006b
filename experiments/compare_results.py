"""Two ``generalisation.py --out-json`` files object by object: on the objects both hold (finished
conditions, and the finished objects of unfinished ones), each condition's and K's mean of one
metric for either file, their difference with its paired standard error (of the per-object differences: a
difference several times it is more than the objects' spread), and on how many objects the second is ahead or behind.
The two must have been scored on the same views (:data:`VIEW_SETTINGS`); the models may differ.

    python experiments/compare_results.py experiments/results/general_machined.json ~/runs/stage8.json

``--per-object`` also lists every object; ``--only`` picks conditions as generalisation.py's does;
``--symmetry-aware`` compares the symmetry-aware values. Objects whose renders differ between the two files (their view
digests, where both files hold them), and with ``--symmetry-aware`` those only one file scored with symmetries, are
named below the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common
import generalisation
import numpy as np

from effgrot_jax import protocol

# the settings that make the views: two files must agree on them for their objects to pair up
VIEW_SETTINGS = ("query_jitter", "seed", "photo_split")


def read_results(path: str) -> dict:
    if not Path(path).is_file():
        raise ValueError(f"`{path}` not found")
    saved = json.loads(Path(path).read_text())
    if "conditions" not in saved:
        raise ValueError(f"`{path}` is not a generalisation.py --out-json file (no 'conditions')")
    return saved


def check_same_views(first: dict, second: dict) -> None:
    """Raises where the two files' queries were cropped or composited differently (:data:`VIEW_SETTINGS`)."""
    a, b = first.get("settings", {}), second.get("settings", {})
    changed = [key for key in VIEW_SETTINGS if a.get(key) != b.get(key)]
    if changed:
        raise ValueError(f"the two files were scored on other views ({', '.join(changed)} differ): not comparable")


def objects_rendered_otherwise(first: dict, second: dict, only: str | None) -> dict[str, list[str]]:
    """``{condition: objects}`` whose views the two files' finished conditions digested differently
    (generalisation.view_digests; files before session 50 hold none): there the renders differ, so a
    difference need not be the models'."""
    found = {}
    for label in [c.label for c in generalisation.select_conditions(only)]:
        a = first["conditions"].get(label, {}).get("view_digests", {})
        b = second["conditions"].get(label, {}).get("view_digests", {})
        differing = sorted(name for name in set(a) & set(b) if a[name] != b[name])
        if differing:
            found[label] = differing
    return found


def scored_objects(saved: dict) -> dict:
    """``{condition: {k: {object: its per_object entry}}}`` of one results file, finished or not."""
    found = {}
    parts = [(label, entry["refs"]) for label, entry in saved["conditions"].items()]
    parts += [(label, protocol.summarize(by_k)) for label, by_k in saved.get("unfinished", {}).items()]
    for label, refs in parts:
        for k, entry in refs.items():
            found.setdefault(label, {}).setdefault(int(k), {}).update(entry["per_object"])
    return found


def per_object(scored: dict, method: str, metric: str, symmetry_aware: bool = False) -> dict:
    """``{condition: {k: {object: value}}}`` of :func:`scored_objects` output; ``symmetry_aware``: the value up
    to each object's symmetries (the plain one for objects scored without)."""
    found = {}
    for label, by_k in scored.items():
        for k, by_object in by_k.items():
            scores = {name: o["symmetry_aware"] if symmetry_aware else o for name, o in by_object.items()}
            found.setdefault(label, {})[k] = {name: o[method][metric] for name, o in scores.items() if method in o}
    return found


def symmetric_in_one_file(first: dict, second: dict, only: str | None) -> dict[str, list[str]]:
    """``{condition: objects}`` of :func:`scored_objects` outputs that one file scored with symmetries and the other
    without (its test set had no models_info.json then): there a symmetry-aware difference is the scoring's."""
    found = {}
    for label in [c.label for c in generalisation.select_conditions(only)]:
        if label not in first or label not in second:
            continue
        differing = {
            name
            for k in set(first[label]) & set(second[label])
            for name in set(first[label][k]) & set(second[label][k])
            if first[label][k][name]["symmetric"] != second[label][k][name]["symmetric"]
        }
        if differing:
            found[label] = sorted(differing)
    return found


def comparison_rows(first: dict, second: dict, only: str | None, per_object_rows: bool) -> list[list]:
    """One row per condition and K with objects in both (and one per object with ``per_object_rows``)."""
    rows = []
    for label in [c.label for c in generalisation.select_conditions(only)]:
        if label not in first or label not in second:
            continue
        for k in sorted(set(first[label]) & set(second[label])):
            names = sorted(set(first[label][k]) & set(second[label][k]))
            if not names:
                continue
            a = np.array([first[label][k][n] for n in names])
            b = np.array([second[label][k][n] for n in names])
            ahead, behind = int(np.sum(b > a)), int(np.sum(b < a))
            difference = f"{b.mean() - a.mean():+.1f}"
            error = f"{np.std(b - a, ddof=1) / np.sqrt(len(names)):.1f}" if len(names) > 1 else "-"
            rows.append(
                [label, k, len(names), float(a.mean()), float(b.mean()), difference, error, f"{ahead} / {behind}"]
            )
            if per_object_rows:
                rows += [["", k, n, float(x), float(y), f"{y - x:+.1f}", "", ""] for n, x, y in zip(names, a, b)]
    return rows


def main(argv: list[str]) -> list[list]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("first", help="generalisation.py --out-json file")
    parser.add_argument("second", help="the file compared with it")
    parser.add_argument("--method", choices=protocol.ALL_METHODS, default="model")
    parser.add_argument("--metric", choices=protocol.METRICS, default="acc15")
    parser.add_argument("--only", default=None, help="semicolon-separated substrings of the conditions' labels")
    parser.add_argument("--per-object", action="store_true", help="also a row per object")
    parser.add_argument(
        "--symmetry-aware", action="store_true", help="the metric up to each symmetric object's symmetries"
    )
    args = parser.parse_args(argv)
    if args.symmetry_aware and args.method not in protocol.SYMMETRY_AWARE:
        raise ValueError(f"--symmetry-aware scores {', '.join(protocol.SYMMETRY_AWARE)}, not {args.method}")
    saved = [read_results(path) for path in (args.first, args.second)]
    check_same_views(*saved)
    scored = [scored_objects(results) for results in saved]
    first, second = (per_object(s, args.method, args.metric, args.symmetry_aware) for s in scored)
    rows = comparison_rows(first, second, args.only, args.per_object)
    if not rows:
        raise ValueError(f"`{args.first}` and `{args.second}` share no scored object of the chosen conditions")
    header = ["condition", "K", "objects", "first", "second", "second - first", "paired SE", "second ahead / behind"]
    scoring = " (symmetry-aware)" if args.symmetry_aware else ""
    print(f"{args.method} {args.metric}{scoring}: first {args.first}, second {args.second}\n")
    print(common.markdown_table(header, rows))
    for label, names in objects_rendered_otherwise(*saved, args.only).items():
        print(f"\n{label}: the two files saw other renders of {', '.join(names)}")
    if args.symmetry_aware:
        for label, names in symmetric_in_one_file(*scored, args.only).items():
            print(f"\n{label}: one file scored {', '.join(names)} with symmetries, the other without")
    return rows


if __name__ == "__main__":
    common.run_main(main)
