"""One checkpoint on every condition a real user meets (issue 8's table): unseen procedural objects
on the tabletop and over the whole sphere with camera roll, and real meshes never trained on; each
on black, and on test photos (never seen in training) with the query crops jittered like a
detector's boxes. Model beside the nearest-reference oracle and the latent nearest neighbour.

    python experiments/generalisation.py --checkpoint src/effgrot_jax/pretrained/general

Test sets are rendered on first use into ``--data-root`` (the commands are in TEST_SETS); the
dev meshes come from ``python experiments/dev_meshes.py``. Writes its section of RESULTS.md and,
with ``--readme``, the same table into README.md. With ``--out-json``, every finished condition, and
every finished object of every unfinished one, is saved at once; ``--resume`` reuses them, so a
killed run goes on where it stopped (at the object), from a copy of the checkpoint or the file
elsewhere too (the model is matched by its contents, :func:`common.model_digest`):

    python experiments/generalisation.py --checkpoint CKPT --out-json ~/runs/general.json --resume

Rows run side by side (``--only``, each into its own ``--out-json``) come together with ``--merge``
(with what ``--out-json`` already holds):

    python experiments/generalisation.py --checkpoint CKPT --out-json ~/runs/general.json \
        --merge ~/runs/black.json ~/runs/photos.json

Two such files (two checkpoints) are compared object by object by ``compare_results.py``.

With ``--references-on-black`` (references as rendered from a mesh, ``onboard --mesh``) a test set's black
row and photo row onboard the same references: run together, each object is onboarded once for both:

    python experiments/generalisation.py --checkpoint CKPT --references-on-black \
        --only 'dev meshes, tabletop, black;dev meshes, tabletop, photos'
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import common
import numpy as np

from effgrot_jax import augment, estimates, files, inplane, photos, protocol
from effgrot_jax import predictor as predictor_lib
from effgrot_jax.datasets import renders

NAME = "generalisation"
DEFAULT_ROOT = photos.cache_root() / "data"
# name -> the data_gen arguments that render it (data_gen version 1 objects: the shipped models' test objects)
_TEST_SET_ARGS = "--procedural-version 1 --procedural 50 --views 150 --size 64 --split-fractions 0 0 1".split()
TEST_SETS = {
    "procedural_test": [*_TEST_SET_ARGS, "--seed", "1"],
    "procedural_sphere_test": [*_TEST_SET_ARGS, "--seed", "3", "--elevation", "-90", "90", "--roll", "30"],
}
_OTHER_VIEWS = ["--views", "256", "--view-seed", "5"]  # 256 other views of the same objects
TEST_SETS.update({f"{name}_extra": [*args, *_OTHER_VIEWS] for name, args in TEST_SETS.items()})
DEV_MESHES = "dev_meshes_tabletop"
# test set -> other renders of its objects to adapt on (--extra-views; the dev meshes' by dev_meshes.py)
ALL_EXTRA_VIEWS = 0  # --extra-views with no N (an N given must be >= 1)
EXTRA_VIEWS = {
    DEV_MESHES: "dev_meshes_tabletop_extra",
    "procedural_test": "procedural_test_extra",
    "procedural_sphere_test": "procedural_sphere_test_extra",
}


class Condition(NamedTuple):
    label: str
    data: str  # a test set name under the data root
    photos: bool  # references and queries on test photos, queries cropped with a jittered box
    target: str  # issue 8's target, Acc@15 at 16 / 32 / 64


CONDITIONS = (
    Condition("procedural, tabletop, black", "procedural_test", False, ">= 80 / 93 / 97"),
    Condition("procedural, tabletop, photos, jittered queries", "procedural_test", True, ">= 75 / 90 / 95"),
    Condition("procedural, whole sphere, roll +-30, black", "procedural_sphere_test", False, ">= 50 / 75 / 90"),
    Condition("procedural, whole sphere, roll +-30, photos, jittered queries", "procedural_sphere_test", True, "-"),
    Condition("dev meshes, tabletop, black", DEV_MESHES, False, ">= 60 / 80 / 92, > latent NN"),
    Condition("dev meshes, tabletop, photos, jittered queries", DEV_MESHES, True, ">= 50 / 70 / 85"),
)


def test_set_complete(folder: Path) -> bool:
    manifest = folder / "manifest.json"
    return manifest.exists() and bool(json.loads(manifest.read_text()).get("complete"))


def ensure_test_set(root: Path, name: str) -> Path:
    """The test set's folder, rendered with data_gen first if it is missing or unfinished (resumes)."""
    folder = root / name
    if test_set_complete(folder):
        return folder
    if name not in TEST_SETS:
        raise ValueError(f"test set {folder} is missing: build it with `python experiments/dev_meshes.py`")
    command = [sys.executable, "-m", "data_gen", "render", "--out", str(folder), *TEST_SETS[name], "--workers", "2"]
    print("rendering:", " ".join(command), file=sys.stderr)
    subprocess.run(command, check=True)
    return folder


def symmetries_digest(folder: Path) -> str | None:
    """SHA-256 of the test set's models_info.json (its objects' symmetries), None where it has none:
    a condition's results are reused only with the symmetries they were scored with (or, finished,
    where the test set is not here to check)."""
    path = folder / renders.MODELS_INFO
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def view_digests(objects, extra_views: dict | None) -> dict[str, str]:
    """``{object name: SHA-256}`` of each object's views as loaded (images and rotations; its other renders'
    too where it adapts on them): two results files whose digests agree saw the same renders, so where their
    numbers differ, the model or the machine's arithmetic made the difference (the photos and jitter come
    from the seed and the code)."""
    found = {}
    for obj in objects:
        digest = hashlib.sha256()
        for views in [obj] + ([extra_views[obj.name]] if extra_views is not None else []):
            digest.update(np.ascontiguousarray(views.images).tobytes())
            digest.update(np.ascontiguousarray(views.rotations, np.float32).tobytes())
        found[obj.name] = digest.hexdigest()
    return found


def condition_objects(
    objects,
    with_photos: bool,
    query_jitter: float,
    seed: int,
    photo_split: str = "test",
    references_on_black: bool = False,
) -> list:
    """The objects as the condition shows them (see :func:`augment.detector_views`)."""
    if not with_photos:
        return list(objects)
    backgrounds = str(photos.photo_dir(photo_split))
    return augment.detector_views(objects, backgrounds, query_jitter, seed, references_on_black)


def table(results: dict, refs: list[int]) -> str:
    """Issue 8's table; a model with a retrieval head adds a column for its retrieval (protocol.RETRIEVAL).
    Rows with symmetric objects (the test set's models_info.json) also give the symmetry-aware Acc@15."""
    retrieval = any(protocol.RETRIEVAL in r["refs"][str(refs[0])] for r in results.values())
    rows = []
    for condition in CONDITIONS:
        if condition.label not in results:
            continue
        by_k = results[condition.label]["refs"]

        def cell(method, key="acc15", by_k=by_k):
            return " / ".join(f"{by_k[str(k)][method][key]:.1f}" for k in refs)

        extra = [cell(protocol.RETRIEVAL)] if retrieval else []
        per_object = by_k[str(refs[0])].get("per_object", {}).values()
        if any(o.get("symmetric") for o in per_object):
            aware = {str(k): by_k[str(k)]["symmetry_aware"] for k in refs}
            symmetric = [cell("model", by_k=aware), cell("latent_nn", by_k=aware)]
        else:
            symmetric = ["-", "-"]
        rows.append(
            [
                condition.label,
                results[condition.label]["objects"],
                cell("model"),
                *extra,
                cell("oracle"),
                cell("latent_nn"),
                cell("model", "acc5"),
                cell("model", "median_err"),
                *symmetric,
                condition.target,
            ]
        )
    header = [
        "condition",
        "objects",
        f"model Acc@15 (K={'/'.join(map(str, refs))})",
        *(["retrieval head"] if retrieval else []),
        "oracle",
        "latent NN",
        "model Acc@5",
        "model median err (deg)",
        "symmetry-aware model Acc@15",
        "symmetry-aware latent NN",
        "target",
    ]
    return common.markdown_table(header, rows)


def add_test_set_args(parser: argparse.ArgumentParser) -> None:
    """The arguments of every script that evaluates one checkpoint on these conditions."""
    parser.add_argument("--checkpoint", required=True, help="shipped model folder, training workdir or checkpoint")
    parser.add_argument("--data-root", default=str(DEFAULT_ROOT), help="folder holding the test sets")
    parser.add_argument("--refs", default="16,32,64", help="reference counts")
    parser.add_argument("--max-objects", type=int, default=None, help="first N objects of every test set")
    parser.add_argument(
        "--estimate", default=None, choices=estimates.ESTIMATES, help="override the model's estimate (estimates.py)"
    )
    parser.add_argument(
        "--adapt-steps",
        type=int,
        default=None,
        help="override the model's test-time adaptation: steps on each object's references (adapt.py; 0: none)",
    )
    parser.add_argument(
        "--adapt-learning-rate",
        type=float,
        default=None,
        help="override the rate of those steps (default: the model's)",
    )


def load_predictor(args):
    """The ``--checkpoint``'s predictor with the ``--estimate`` and adaptation overrides of :func:`add_test_set_args`."""
    loaded = common.load_checkpoint(args.checkpoint, args.estimate)
    if args.adapt_steps is None and args.adapt_learning_rate is None:
        return loaded
    steps = loaded.adapt_steps if args.adapt_steps is None else args.adapt_steps
    return loaded.with_adapt_steps(steps, args.adapt_learning_rate)


def select_conditions(only: str | None) -> list[Condition]:
    """The conditions whose label contains one of the semicolon-separated substrings of ``only`` (all if None)."""
    return [c for c in CONDITIONS if only is None or any(s.strip() in c.label for s in only.split(";"))]


def run_settings(args, predictor, refs: list[int]) -> dict:
    """What a condition's results depend on besides its test set: a resumed run must match them. The
    model is compared by :func:`common.model_digest`, so a run resumes from a copy of its checkpoint elsewhere."""
    return {
        "model": common.model_digest(predictor),
        "estimate": predictor.estimate,
        "inplane_aug": predictor.inplane_policy(args.inplane_aug),
        "adapt_steps": predictor.adapt_steps,
        "adapt_learning_rate": predictor.adapt_learning_rate,
        "refs": refs,
        "max_objects": args.max_objects,
        "query_jitter": args.query_jitter,
        "seed": args.seed,
        "photo_split": args.photo_split,
        **({"onboard_symmetries": True} if args.onboard_symmetries else {}),  # absent: earlier files resume
        **({"references_on_black": True} if args.references_on_black else {}),
        **({"segmenter_adapt_steps": predictor.segmenter_adapt_steps} if predictor.segmenter_adapt_steps else {}),
        **({"adapt_query_views": predictor.adapt_query_views} if predictor.adapt_query_views else {}),
        **({"query_mask_choices": list(predictor.query_mask_choices)} if predictor.query_mask_choices else {}),
        **({"extra_views": True} if args.extra_views is not None else {}),
        **({"extra_views_first": args.extra_views} if args.extra_views not in (None, ALL_EXTRA_VIEWS) else {}),
        # since session 43 onboarding with extra views chooses each object's estimate on them (Onboarded.estimate)
        **(
            {"estimate_chosen_on_extra_views": True}
            if args.extra_views is not None and predictor.estimate != "regression"
            else {}
        ),
        # since session 44 an adapted segmenter also adapts on the extra views (Predictor.onboard)
        **(
            {"segmenter_adapts_on_extra_views": True}
            if args.extra_views is not None and predictor.segmenter_adapt_steps
            else {}
        ),
    }


def render_count(text: str) -> int:
    """``--extra-views N``: N >= 1."""
    count = int(text)
    if count < 1:
        raise argparse.ArgumentTypeError(f"the first N >= 1 renders of each object (no N: all), got {count}")
    return count


def first_views(views, count: int | None):
    """The first ``count`` views (all if None) of an ObjectViews; an error where it has fewer."""
    if count is not None and len(views.rotations) < count:
        raise ValueError(f"--extra-views {count}: {views.name!r} has {len(views.rotations)} other renders")
    keep = slice(count)
    return views._replace(
        **{
            field: getattr(views, field)[keep]
            for field in ("images", "rotations", "masks", "query_images")
            if getattr(views, field) is not None
        }
    )


def other_renders(folder: Path, objects, crop_size: int, count: int | None) -> dict:
    """``{object name: ObjectViews}``: the first ``count`` (all if None) renders of each of ``objects`` in
    ``folder`` (an :data:`EXTRA_VIEWS` test set); ValueError naming the objects it has none of."""
    names = {obj.name for obj in objects}
    extras = common.load_test_objects(str(folder), "test", crop_size, None)
    found = {o.name: first_views(o, count) for o in extras if o.name in names}
    missing = sorted(names - set(found))
    if missing:
        raise ValueError(f"--extra-views: {folder} has no renders of {missing}")
    return found


def run_paths(args) -> dict:
    """Where the results came from (kept beside the settings; a resumed run need not match them)."""
    return {
        "checkpoint": str(Path(args.checkpoint).resolve()),
        "data_root": str(Path(args.data_root).expanduser().resolve()),
    }


class Unfinished(NamedTuple):
    """A condition's finished objects: ``{k: {object: per-query errors}}`` and the symmetries digest
    (:func:`symmetries_digest`) of the test set they were scored on."""

    symmetries: str | None
    errors: dict


def on_new_symmetries(resumed: Unfinished, objects, symmetries: str | None, label: str) -> Unfinished:
    """``resumed`` (an unfinished condition's errors) on the test set's symmetries now, of digest
    ``symmetries``: the errors of the objects scored without symmetries that have none now are kept (a
    ``models_info.json`` written later changes only the symmetric objects' errors); the others are
    computed again."""
    plain = {obj.name for obj in objects if protocol.object_symmetries(obj) is None}
    kept = {
        k: {name: e for name, e in by_object.items() if name in plain and "symmetry_aware" not in e}
        for k, by_object in resumed.errors.items()
    }
    again = sorted({name for k, by_object in resumed.errors.items() for name in by_object if name not in kept[k]})
    print(
        f"{label}: its test set's symmetries changed: {', '.join(again) or 'no finished object'} computed again",
        file=sys.stderr,
    )
    return Unfinished(symmetries, kept)


def reused_results(args, settings: dict) -> tuple[dict, dict]:
    """What the run starts from: ``{label: results}`` of the finished conditions and ``{label:
    Unfinished}`` (errors of :func:`protocol.per_query_errors`) of the finished objects of unfinished
    ones, from ``--out-json`` (with ``--resume`` or ``--merge``) and from every ``--merge`` file (rows
    run side by side into files of their own). Raises where one was written with other settings, or
    where two hold the same condition finished with different results, or unfinished on other symmetries."""
    for flag, given in (("--resume", args.resume), ("--merge", args.merge)):
        if given and not args.out_json:
            raise ValueError(f"`{flag}` reuses and writes the results of `--out-json`: give it")
    missing = [path for path in args.merge if not Path(path).is_file()]
    if missing:
        raise ValueError(f"`--merge` files not found: {', '.join(missing)}")
    reusing = args.resume or args.merge
    paths = [*([args.out_json] if reusing and Path(args.out_json).exists() else []), *args.merge]
    root = Path(args.data_root).expanduser()
    saved = {path: saved_results(path, settings, root) for path in paths}
    done, done_in = {}, {}
    for path, (file_done, _) in saved.items():
        for label, result in file_done.items():
            if done.setdefault(label, result) != result:
                raise ValueError(f"{label!r} is finished in two of {done_in[label]} and {path} with other results")
            done_in.setdefault(label, path)
    unfinished, unfinished_in = {}, {}
    for path, (_, file_unfinished) in saved.items():
        for label, found in file_unfinished.items():
            if label in done:
                continue
            known = unfinished.setdefault(label, Unfinished(found.symmetries, {}))
            if known.symmetries != found.symmetries:
                raise ValueError(
                    f"{label!r} is unfinished in {unfinished_in[label]} and {path} on other symmetries: "
                    "merge only the one scored on the test set as it is now"
                )
            unfinished_in.setdefault(label, path)
            for k, by_object in found.errors.items():
                merged = known.errors.setdefault(k, {})
                for name, errors in by_object.items():
                    if name in merged and _lists(merged[name]) != _lists(errors):
                        raise ValueError(f"{label!r}: {name} has other errors in {unfinished_in[label]} and {path}")
                    merged[name] = errors
    return done, unfinished


def saved_results(path: str, settings: dict, root: Path) -> tuple[dict, dict]:
    """One results file's finished conditions, those whose test set's symmetries changed since left
    out (kept where the test set is not here, or not completely, to check), and its
    :class:`Unfinished` ones (their symmetries are checked where the test set is sure to be there,
    before the condition runs)."""
    saved = json.loads(Path(path).read_text())
    saved_settings = saved.get("settings", {})
    if saved_settings != settings:
        changed = sorted(k for k in {*settings, *saved_settings} if saved_settings.get(k) != settings.get(k))
        raise ValueError(
            f"`{path}` holds results of other settings ({', '.join(changed)}): not reused "
            "(move it, or write this run to another --out-json)"
        )
    digests = saved.get("unfinished_symmetries", {})
    if not isinstance(digests, dict):  # files written before session 32: one unfinished condition, one digest
        digests = dict.fromkeys(saved.get("unfinished", {}), digests)
    unfinished = {
        label: Unfinished(digests.get(label), {int(k): _arrays(e) for k, e in by_k.items()})
        for label, by_k in saved.get("unfinished", {}).items()
    }
    done = {}
    for condition in CONDITIONS:
        if condition.label not in saved["conditions"]:
            continue
        folder, kept = root / condition.data, saved["conditions"][condition.label]
        if not test_set_complete(folder):
            print(f"{condition.label}: its test set {folder} is not complete here, saved results kept", file=sys.stderr)
        elif kept.get("symmetries") != symmetries_digest(folder):
            print(f"{condition.label}: its test set's symmetries changed, computed again", file=sys.stderr)
            continue
        done[condition.label] = kept
    return done, unfinished


def _lists(tree: dict) -> dict:
    return {key: _lists(v) if isinstance(v, dict) else np.asarray(v).tolist() for key, v in tree.items()}


def _arrays(tree: dict) -> dict:
    return {key: _arrays(v) if isinstance(v, dict) else np.asarray(v, np.float64) for key, v in tree.items()}


def condition_errors(
    predictor,
    objects: dict,
    refs: list[int],
    inplane_aug,
    errors: dict,
    save,
    onboard_symmetries: bool = False,
    extra_views: dict | None = None,
) -> dict:
    """:func:`protocol.per_query_errors` of conditions onboarded alike (:func:`onboarding_groups`), object by
    object: ``objects`` ``{label: objects}``, the same objects in the same order; the first label's are
    onboarded and every other's queries are predicted by that onboarding (:func:`protocol.twin_predictions`).
    Returns ``{label: errors}``, starting from ``errors`` (the same form): an object is skipped where every
    label holds it, else computed for every label (the run is deterministic: the same errors), and
    ``save(errors)`` runs after each; ``extra_views``: see per_query_errors."""
    labels = list(objects)
    errors = {label: {k: dict(errors.get(label, {}).get(k, {})) for k in refs} for label in labels}
    onboarded_label, twin_labels = labels[0], labels[1:]
    for number, obj in enumerate(objects[onboarded_label]):
        if all(obj.name in errors[label][k] for label in labels for k in refs):
            continue

        def predict_twins(name, k, predictions, number=number):
            for label in twin_labels:
                twin = objects[label][number]
                if twin.name != name:
                    raise ValueError(f"{label!r}: object {number} is {twin.name!r}, onboarded as {name!r}")
                twin_predictions = protocol.twin_predictions(predictor, predictions, twin, k)
                errors[label][k][name] = protocol.query_errors(predictor, twin_predictions, twin)

        found = protocol.per_query_errors(
            predictor,
            [obj],
            refs,
            inplane_aug,
            onboard_symmetries=onboard_symmetries,
            on_predictions=predict_twins,
            extra_views=extra_views,
        )
        for k, by_object in found.items():
            errors[onboarded_label][k].update(by_object)
        save(errors)
        print(f"  [{number + 1}/{len(objects[onboarded_label])}] {obj.name}", file=sys.stderr, flush=True)
    return errors


def onboarding_groups(conditions: list[Condition], references_on_black: bool) -> list[list[Condition]]:
    """The conditions, in order, grouped by how their objects are onboarded: with ``references_on_black``
    a test set's black row and its photo row onboard the same references (on black, with the same masks and
    renders), so that the photo row's queries are predicted by the black row's onboarding; else one each."""
    if not references_on_black:
        return [[condition] for condition in conditions]
    groups = []
    for condition in conditions:
        shared = next((g for g in groups if g[0].data == condition.data), None)
        if shared is None:
            groups.append([condition])
        else:
            shared.append(condition)
    return [sorted(group, key=lambda c: c.photos) for group in groups]


def main(argv: list[str]) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_test_set_args(parser)
    parser.add_argument("--query-jitter", type=float, default=0.1, help="crop-box shift and scale of the queries")
    parser.add_argument("--seed", type=int, default=0, help="backgrounds and jitter follow it")
    parser.add_argument(
        "--photo-split",
        choices=sorted(photos.SPLITS),
        default="test",
        help="photos behind the photo rows; 'train' (seen in training) measures the cost of unseen photos",
    )
    parser.add_argument(
        "--only", default=None, help="semicolon-separated substrings: run only the conditions whose label contains one"
    )
    inplane.add_policy_argument(parser)  # an explicit policy or estimate writes its own section
    parser.add_argument(
        "--out-json", default=None, help="also write every condition's results.json here, after each object"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="reuse the conditions and objects --out-json already holds for the same settings",
    )
    parser.add_argument(
        "--merge",
        nargs="+",
        default=[],
        metavar="JSON",
        help="also reuse the conditions and objects of these --out-json files of the same settings (rows run side "
        "by side), and write them with what --out-json holds into --out-json",
    )
    parser.add_argument(
        "--onboard-symmetries",
        action="store_true",
        help="onboard symmetric objects (the test set's models_info.json) with their symmetries; own section",
    )
    parser.add_argument(
        "--segmenter-adapt-steps",
        type=int,
        default=None,
        help="override the model's segmenter adaptation: steps on each object's references and their masks "
        "(adapt.adapt_segmenter; 0: none); own section",
    )
    parser.add_argument(
        "--adapt-query-views",
        type=int,
        default=None,
        help="override the model's: net adaptation predicts each held-out reference half the time from one of "
        "this many query-like copies, else from itself (adapt.query_views, from the references' masks; 0: always "
        "from itself); own section",
    )
    predictor_lib.add_query_mask_choices_argument(parser, "default: the model's; own section")
    parser.add_argument(
        "--references-on-black",
        action="store_true",
        help="photo rows: references on their black background, as rendered from a mesh (onboard --mesh); "
        "the queries as in the plain row; own section (a test set's black row run beside shares its onboarding)",
    )
    parser.add_argument(
        "--extra-views",
        nargs="?",
        type=render_count,
        const=ALL_EXTRA_VIEWS,
        default=None,
        metavar="N",
        help="adapt each object on other renders of it, never scored (the test set's EXTRA_VIEWS folder, from "
        "dev_meshes.py for the dev meshes, rendered on first use for the procedural sets), as onboarding from a mesh can: the first N of them (none given: "
        "all); own section",
    )
    parser.add_argument("--readme", default=None, help="also write the table into this README's section")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    refs = common.parse_counts(args.refs, "--refs")
    root = Path(args.data_root).expanduser()
    predictor = load_predictor(args)
    if args.segmenter_adapt_steps is not None:
        predictor = predictor.with_segmenter_adapt_steps(args.segmenter_adapt_steps)
    if args.adapt_query_views is not None:
        predictor = predictor.with_adapt_query_views(args.adapt_query_views)
    if args.query_mask_choices is not None:
        predictor = predictor.with_query_mask_choices(args.query_mask_choices)
    conditions = select_conditions(args.only)
    if args.extra_views is not None:
        if not predictor.adapt_steps:
            raise ValueError("--extra-views are views to adapt on, and the model adapts 0 steps (--adapt-steps N)")
        if predictor.adapt_query_views:
            raise ValueError("--extra-views replace the held-out references query-like copies are made of: give one")
    settings, paths = run_settings(args, predictor, refs), run_paths(args)
    done, unfinished = reused_results(args, settings)
    folders = {c.data: ensure_test_set(root, c.data) for c in conditions if c.label not in done}
    if args.extra_views is not None:
        folders.update({EXTRA_VIEWS[data]: ensure_test_set(root, EXTRA_VIEWS[data]) for data in list(folders)})

    def write_record():
        """Every finished condition and every unfinished one's finished objects, run or reused."""
        if not args.out_json:
            return
        record = {"settings": settings, "paths": paths, "conditions": done}
        if unfinished:
            record["unfinished"] = {label: _lists(found.errors) for label, found in unfinished.items()}
            record["unfinished_symmetries"] = {label: found.symmetries for label, found in unfinished.items()}
        files.write_text_atomic(args.out_json, json.dumps(record, indent=1))

    results = {}
    for group in onboarding_groups(conditions, args.references_on_black):
        for condition in group:
            if condition.label in done:
                print(f"== {condition.label}\nreused (--out-json with --resume, or --merge)", file=sys.stderr)
                results[condition.label] = done[condition.label]
        group = [c for c in group if c.label not in done]
        if not group:
            continue
        print("== " + "\n== ".join(c.label for c in group), file=sys.stderr)
        data = group[0].data
        loaded = common.load_test_objects(str(folders[data]), "test", predictor.crop_size, args.max_objects)
        symmetries = symmetries_digest(folders[data])
        for condition in group:
            resumed = unfinished.get(condition.label)
            if resumed is not None and resumed.symmetries != symmetries:
                unfinished[condition.label] = on_new_symmetries(resumed, loaded, symmetries, condition.label)
        objects = {
            c.label: condition_objects(
                loaded, c.photos, args.query_jitter, args.seed, args.photo_split, args.references_on_black
            )
            for c in group
        }
        extra_views = None
        if args.extra_views is not None:  # before any object runs
            count = None if args.extra_views == ALL_EXTRA_VIEWS else args.extra_views
            extra_views = other_renders(folders[EXTRA_VIEWS[data]], loaded, predictor.crop_size, count)

        def save(errors, symmetries=symmetries):
            unfinished.update({label: Unfinished(symmetries, found) for label, found in errors.items()})
            write_record()

        errors = condition_errors(
            predictor,
            objects,
            refs,
            args.inplane_aug,
            {label: found.errors for label, found in unfinished.items() if label in objects},
            save,
            args.onboard_symmetries,
            extra_views,
        )
        digests = view_digests(loaded, extra_views)
        for condition in group:
            results[condition.label] = {
                **protocol.results_of_errors(predictor, errors[condition.label], args.inplane_aug),
                "symmetries": symmetries,
                "view_digests": digests,
            }
            done[condition.label] = results[condition.label]
            unfinished.pop(condition.label, None)
        print(table(results, refs), file=sys.stderr)
        write_record()
    results = {c.label: results[c.label] for c in conditions}
    if args.merge:  # the merged rows are written even where none of them ran
        write_record()

    policy = predictor.inplane_policy(args.inplane_aug)
    photo_words = {
        "test": "test split of `effgrot_jax.photos` (never used in training),",
        "train": "training split of `effgrot_jax.photos` (the photos training saw),",
    }[args.photo_split]
    adaptation_words = ""
    if predictor.segmenter_adapt_steps:
        on_what = (
            "the references, the other renders and their masks"
            if args.extra_views is not None
            else "the references and their masks"
        )
        adaptation_words = f"; segmenter adaptation: {predictor.segmenter_adapt_steps} steps on {on_what}"
    if predictor.adapt_query_views:
        copies = predictor.adapt_query_views
        adaptation_words += (
            f"; held-out references predicted half the time from one of {copies} query-like copies of each"
        )
    if predictor.query_mask_choices:
        powers = ", ".join(f"{p:g}" for p in predictor.query_mask_choices)
        adaptation_words += f"; each query also at foreground power {powers}, the least spread prediction kept"
    if args.extra_views is not None:
        how_many = "" if args.extra_views == ALL_EXTRA_VIEWS else f"{args.extra_views} "
        adaptation_words += (
            f"; adapted on {how_many}other renders of each object (never its queries), as rendered and on photos"
        )
        if predictor.estimate != "regression":
            adaptation_words += (
                "; where the references are dense, every 8th of their viewpoints held out to choose between "
                "the estimate and the regression per object"
            )
    body = (
        f"Checkpoint `{args.checkpoint}` (estimate: {predictor.estimate}; in-plane augmentation: {policy}, inplane.py; "
        f"test-time adaptation: {predictor.adapt_steps} steps at rate {predictor.adapt_learning_rate:g}, adapt.py"
        f"{adaptation_words}); Acc@15 in percent at K = {', '.join(map(str, refs))} FPS references, "
        f"every other view a query, averaged over objects. Photos: the {photo_words} "
        f"behind {'the queries (references on black)' if args.references_on_black else 'references and queries'}; "
        "queries cropped with a box shifted and "
        f"scaled by up to {args.query_jitter:.0%}.\n\n{table(results, refs)}"
    )
    command = common.command_line(NAME, argv)
    section, title = NAME, "Generalisation: backgrounds, detector boxes, viewpoints, real meshes"
    if args.inplane_aug is not None:
        section, title = f"{section}_inplane_{policy}", title + f", in-plane augmentation {policy!r} at test time"
    if args.estimate is not None:  # an explicit estimate, like a policy, writes its own section
        section, title = f"{section}_estimate_{args.estimate}", title + f", estimate {args.estimate!r}"
    if args.adapt_steps is not None:
        section, title = f"{section}_adapt_{args.adapt_steps}", title + f", {args.adapt_steps} adaptation steps"
    if args.adapt_learning_rate is not None:
        rate = f"{args.adapt_learning_rate:g}"
        section, title = f"{section}_adapt_rate_{rate}", title + f", adaptation at rate {rate}"
    if args.onboard_symmetries:
        section, title = f"{section}_onboard_symmetries", title + ", symmetric objects onboarded with their symmetries"
    if args.segmenter_adapt_steps is not None:
        steps = args.segmenter_adapt_steps
        section, title = f"{section}_segmenter_adapt_{steps}", title + f", the segmenter adapted {steps} steps"
    if args.adapt_query_views is not None:
        copies = args.adapt_query_views
        section, title = f"{section}_adapt_query_views_{copies}", title + f", adapted on {copies} query-like copies"
    if args.query_mask_choices is not None:
        powers = "_".join(f"{p:g}" for p in args.query_mask_choices) or "none"
        section, title = f"{section}_query_mask_choices_{powers}", title + f", query mask choices {powers}"
    if args.references_on_black:
        section, title = f"{section}_references_on_black", title + ", references on black (as from a mesh)"
    if args.extra_views is not None:
        count = "" if args.extra_views == ALL_EXTRA_VIEWS else f"_{args.extra_views}"
        section, title = f"{section}_extra_views{count}", title + ", adapted on other renders of each object"
    common.write_section(args.results, section, title, body, command)
    if args.readme:
        common.write_section(args.readme, section, "Results on every condition", body, command)
    return results


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    common.run_main(main)
