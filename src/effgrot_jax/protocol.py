"""The evaluation protocol, one definition for the training loop's validation and the evaluation CLI.

Per object and number of references K: the references are chosen by farthest-point sampling over
the views' rotations (deterministic, starting at view 0) and every view that is not a reference
is a query. Objects with a separate query set (:class:`~effgrot_jax.datasets.types.EvalObject`,
e.g. BOP: references from the train split, queries from the test split) take the K references
from their reference pool by FPS and every query view. Views with ``query_images`` (a query's
crop, e.g. a detector's, differing from the reference's) are queried through those images.
In-plane augmentation (paper 4.1) adds to every reference its in-plane rolls by
``inplane.INPLANE_ANGLES_DEG``, so K references become ``K * len(INPLANE_ANGLES_DEG)`` (the angle 0
is the reference itself). ``inplane_aug`` is its policy (``inplane.POLICIES``; None: the
predictor's own, as :meth:`~effgrot_jax.predictor.Predictor.onboard` applies it), decided per
object and K from the reference rotations.

Methods, all given the same references: ``model`` (the network), ``oracle`` (copies the rotation
of the reference nearest in rotation to the ground truth: the upper bound of template matching),
``latent_nn`` (copies the rotation of the reference whose standardised latent is nearest in L2),
and for a network with a retrieval head ``retrieval`` (copies the rotation of the reference its
head scores highest).

Metrics (angular error = geodesic distance to the ground truth in degrees): ``acc5``, ``acc10``,
``acc15`` (percent of queries with error strictly below 5, 10, 15 degrees), ``mean_err``,
``median_err`` (degrees). Per object over its queries; the top-level numbers are the averages
of the per-object numbers (every object weighs the same).

Symmetric objects (``ObjectViews.symmetries``, e.g. from BOP's ``models_info.json``): beside the
plain error, the symmetry-aware one, ``min_S angle(R_pred, R_gt S)`` over the object's symmetry
group, for ``model``, ``latent_nn`` and for the symmetry-aware ``oracle`` (the reference nearest
under that distance): ``SYMMETRY_AWARE`` (``effgrot_jax.symmetry``). For objects without symmetries it is
the plain error.

A predictor that uses the references' masks (``uses_masks``: segmenter adaptation, or net adaptation on
query-like copies) onboards each object's references with their masks, where the views have them
(:func:`onboards_with_masks`): with ``segmenter_adapt_steps``, its references and queries are then encoded
behind the segmenter fine-tuned on those K references (``adapt.adapt_segmenter``), per object and K.
Given ``extra`` views of an object (other labelled renders of it, never its queries), the predictor
onboards it from its images and adapts on them (``Predictor.onboard``'s ``extra_images``).

This module knows no file format: it takes a ``predictor`` (a :class:`~effgrot_jax.predictor.Predictor`:
``encode``, ``encode_queries``, ``encodes_queries_apart``, ``onboard_latents``, ``predict_latents``,
``latent_stats``, ``encoder_name``, and for onboarding with masks ``uses_masks``, ``onboard``,
``reference_views``) and records.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import jax
import numpy as np

from effgrot_jax import adapt, baselines, rotations, symmetry
from effgrot_jax.datasets.types import EvalObject

METHODS = ("model", "oracle", "latent_nn")
METRICS = ("acc5", "acc10", "acc15", "mean_err", "median_err")
SYMMETRY_AWARE = ("model", "oracle", "latent_nn")  # methods also scored with the symmetry-aware error
RETRIEVAL = "retrieval"  # the method a network with a retrieval head adds
ALL_METHODS = (*METHODS, RETRIEVAL)


def methods_of(predictor) -> tuple[str, ...]:
    """The methods evaluated for ``predictor``: METHODS, and RETRIEVAL for a net with a retrieval head."""
    return METHODS + ((RETRIEVAL,) if predictor.net.retrieval_dim else ())


def metrics(errors_deg) -> dict:
    """Acc@5/10/15 (percent) and mean/median error (degrees) of per-query errors (Q,)."""
    errors_deg = np.asarray(errors_deg, np.float64)
    if errors_deg.ndim != 1 or errors_deg.size == 0:
        raise ValueError(f"`errors_deg` must be a non-empty 1-D array, got shape {errors_deg.shape}")
    return {
        "acc5": rotations.accuracy_at(errors_deg, 5.0),
        "acc10": rotations.accuracy_at(errors_deg, 10.0),
        "acc15": rotations.accuracy_at(errors_deg, 15.0),
        "mean_err": float(np.mean(errors_deg)),
        "median_err": float(np.median(errors_deg)),
    }


def average_metrics(per_object: Sequence[dict]) -> dict:
    """Average of per-object metric dicts, key by key."""
    return {key: float(np.mean([m[key] for m in per_object])) for key in METRICS}


def split_references(view_rotations: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """FPS reference indices (k,) over rotations (V, 3, 3), and the query indices (V - k,) in order."""
    ref_idx = rotations.farthest_point_sampling(np.asarray(view_rotations), k, start=0)
    query_idx = np.setdiff1d(np.arange(len(view_rotations)), ref_idx)
    return ref_idx, query_idx


angular_errors_deg = jax.jit(rotations.geodesic_angle_deg)  # (..., 3, 3) x (..., 3, 3) -> (...) degrees


@jax.jit
def _oracle(ref_rotations, query_rotations):
    return baselines.nearest_reference_oracle(ref_rotations, query_rotations)[0]


@jax.jit
def _latent_nn(ref_latents, ref_rotations, query_latents, mean, std):
    return baselines.latent_nearest_neighbour(ref_latents, ref_rotations, query_latents, mean, std)[0]


def pool_and_queries(obj):
    """(name, pool ObjectViews, queries ObjectViews | None) of an ObjectViews or EvalObject."""
    if isinstance(obj, EvalObject):
        return obj.name, obj.references, obj.queries
    return obj.name, obj, None


def onboards_with_masks(predictor, obj) -> bool:
    """Whether ``predictor`` onboards ``obj`` (ObjectViews or EvalObject) from its references' images and
    masks (``uses_masks``: a segmenter adapted to them, or net adaptation on their query-like copies);
    raises ValueError where it would and the reference pool has no images or no masks."""
    name, pool, _ = pool_and_queries(obj)
    if not getattr(predictor, "uses_masks", False):
        return False
    if pool.images is None or pool.masks is None:
        raise ValueError(f"object {name!r}: onboarding with masks needs its views' images and masks")
    return True


def object_symmetries(obj) -> np.ndarray | None:
    """The symmetry rotations (S, 3, 3) of an ObjectViews or EvalObject (its queries'), or None."""
    _, pool, queries = pool_and_queries(obj)
    return (pool if queries is None else queries).symmetries


def symmetry_aware_errors(predictions: dict, symmetries: np.ndarray) -> dict:
    """``{method: (Q,) degrees}`` of :data:`SYMMETRY_AWARE` from :func:`object_predictions` output;
    the oracle re-chooses its reference under the symmetry-aware distance."""
    truth = predictions["query_rotations"]
    chosen = {
        "model": predictions["model"],
        "oracle": symmetry.nearest_reference(predictions["ref_rotations"], truth, symmetries),
        "latent_nn": predictions["latent_nn"],
    }
    return {m: symmetry.symmetric_error_deg(chosen[m], truth, symmetries) for m in SYMMETRY_AWARE}


def check_inputs(objects, refs_list) -> list[int]:
    """Raises ValueError on anything that would fail mid-run; returns the sorted K values.

    Views without images (``images`` None: latents given instead) skip the image checks.
    """
    refs_list = sorted({int(k) for k in refs_list})
    if not refs_list or refs_list[0] < 1:
        raise ValueError(f"`refs_list` must hold positive reference counts, got {refs_list}")
    if not objects:
        raise ValueError("`objects` is empty: nothing to evaluate")
    for obj in objects:
        name, pool, queries = pool_and_queries(obj)
        if pool.images is not None and (pool.images.ndim != 4 or pool.images.shape[1] != pool.images.shape[2]):
            raise ValueError(f"object {name!r}: images must be square crops (V, S, S, 3), got {pool.images.shape}")
        if pool.query_images is not None and pool.query_images.shape != pool.images.shape:
            raise ValueError(
                f"object {name!r}: query_images {pool.query_images.shape} differ from images {pool.images.shape}"
            )
        if queries is not None and queries.images.shape[1:] != pool.images.shape[1:]:
            raise ValueError(
                f"object {name!r}: query crops {queries.images.shape[1:]} differ from references {pool.images.shape[1:]}"
            )
        needed = refs_list[-1] + (1 if queries is None else 0)
        if len(pool.rotations) < needed:
            raise ValueError(
                f"object {name!r} has {len(pool.rotations)} views, fewer than the {needed} needed for "
                f"{refs_list[-1]} references" + (" plus one query" if queries is None else "")
            )
        if queries is not None and len(queries.rotations) == 0:
            raise ValueError(f"object {name!r} has no query views")
    return refs_list


def query_images_of(obj) -> np.ndarray | None:
    """The query crops of an ObjectViews or EvalObject: the separate queries' (Q, S, S, 3), or every
    view's ``query_images`` (V, S, S, 3), or None where the pool's own images are the queries."""
    _, pool, queries = pool_and_queries(obj)
    return pool.query_images if queries is None else queries.images


def encode_object(predictor, obj) -> tuple[np.ndarray, np.ndarray | None]:
    """(pool latents, query latents or None) of an ObjectViews or EvalObject: the query latents are
    those of the separate queries, or of every view's ``query_images``, or where the predictor encodes
    queries apart (``encodes_queries_apart``) of every view's image (None: the pool's latents serve)."""
    pool = pool_and_queries(obj)[1]
    query_images = query_images_of(obj)
    if query_images is None and predictor.encodes_queries_apart:
        query_images = pool.images
    return predictor.encode(pool.images), None if query_images is None else predictor.encode_queries(query_images)


def encoded_extra_views(predictor, views):
    """``adapt.ExtraViews`` of an object's extra views (ObjectViews, with their masks where it has them)."""
    return predictor.encode_extra_views(views.images, views.rotations, views.masks)


def reference_latents(predictor, pool, pool_latents, ref_idx, inplane_aug: str | None = None):
    """Latents (K', h, w, C) and rotations (K', 3, 3) float32 of the references ``ref_idx`` of a view
    pool (``ObjectViews``, its latents (V, h, w, C)), as the predictor onboards them: the pool's own
    latents, or where ``inplane_aug`` (None: the predictor's policy) rolls them, the rolled views'."""
    ref_rotations = np.asarray(pool.rotations[ref_idx], np.float32)
    if not predictor.rolls_references(ref_rotations, inplane_aug):
        return pool_latents[ref_idx], ref_rotations
    if pool.images is None:
        raise ValueError(f"object {pool.name!r}: in-plane rolled references need its images, and it has latents only")
    ref_images, ref_rotations = predictor.reference_views(pool.images[ref_idx], ref_rotations, inplane_aug)
    return predictor.encode(ref_images), ref_rotations


def object_predictions(
    predictor,
    obj,
    k: int,
    inplane_aug: str | None = None,
    latents=None,
    onboard_symmetries: bool = False,
    extra=None,
) -> dict:
    """Every method's predictions for one object with ``k`` references.

    ``obj``: ``ObjectViews`` or :class:`EvalObject`; ``latents``: its precomputed
    ``(pool latents, query latents or None)`` (:func:`encode_object` when None);
    ``onboard_symmetries``: a symmetric object is onboarded with its symmetries
    (``Predictor.onboard_latents``), as a user who knows them would; ``extra``: views of the object to
    adapt on, or None: ObjectViews (``Predictor.onboard``'s ``extra_images``, with their masks), or their
    ``adapt.ExtraViews`` (``Predictor.encode_extra_views``) to reuse across K. A predictor that onboards
    with masks (:func:`onboards_with_masks`) encodes the object again from its images, ignoring ``latents``,
    and takes ``extra`` as ObjectViews only. Returns
    ``{"ref_latents" (K', h, w, C), "ref_rotations" (K', 3, 3), "query_rotations" (Q, 3, 3), "model",
    "oracle", "latent_nn" (Q, 3, 3), "onboarded"}`` (and "retrieval", see :func:`methods_of`); a predictor
    with ``query_mask_choices`` predicts "model" from the query images (``Predictor.predict``). K' = k, or
    ``k * len(INPLANE_ANGLES_DEG)`` where ``inplane_aug`` (a policy, see the module docstring) rolls the
    references; "onboarded" is the predictor's ``Onboarded`` object, to predict more queries without
    onboarding again (:func:`twin_predictions`).
    """
    _, pool, queries = pool_and_queries(obj)
    symmetries = object_symmetries(obj) if onboard_symmetries else None
    ref_idx, query_idx, query_rotations = _split(obj, k)
    if onboards_with_masks(predictor, obj):
        masks = None if pool.masks is None else pool.masks[ref_idx]
        extra_views = {}
        if isinstance(extra, adapt.ExtraViews):
            raise ValueError("a predictor that onboards with masks encodes extra views itself: pass ObjectViews")
        if extra is not None:
            extra_views = dict(extra_images=extra.images, extra_rotations=extra.rotations, extra_masks=extra.masks)
        onboarded = predictor.onboard(
            pool.images[ref_idx], pool.rotations[ref_idx], inplane_aug, symmetries, masks=masks, **extra_views
        )
        ref_latents = onboarded.latents
        _, ref_rotations = predictor.reference_views(pool.images[ref_idx], pool.rotations[ref_idx], inplane_aug)
        ref_rotations = np.asarray(ref_rotations, np.float32)
        query_latents = predictor.encode_queries(_query_crops(obj, query_idx), onboarded)
    else:
        pool_latents, query_latents = encode_object(predictor, obj) if latents is None else latents
        if queries is None:
            query_latents = (pool_latents if query_latents is None else query_latents)[query_idx]
        ref_latents, ref_rotations = reference_latents(predictor, pool, pool_latents, ref_idx, inplane_aug)
        if extra is not None and not isinstance(extra, adapt.ExtraViews):
            extra = encoded_extra_views(predictor, extra)
        onboarded = predictor.onboard_latents(ref_latents, ref_rotations, symmetries, extra=extra)
    chosen = _chosen_from_images(predictor, onboarded, obj, query_idx)
    return _predictions(predictor, onboarded, ref_latents, ref_rotations, query_latents, query_rotations, chosen)


def twin_predictions(predictor, predictions: dict, twin, k: int) -> dict:
    """:func:`object_predictions` output for ``twin`` with ``k`` references, predicted by the onboarding in
    ``predictions`` (that function's output for ``k`` references of an object with the same reference pool,
    masks, symmetries and extra views, and other queries; e.g. views on black, and ``twin`` their photo
    copies) without onboarding again; with ``query_mask_choices`` "model" from the twin's query images, as there."""
    ref_idx, query_idx, query_rotations = _split(twin, k)
    onboarded_rotations = np.asarray(predictions["ref_rotations"])
    twin_rotations = np.asarray(pool_and_queries(twin)[1].rotations[ref_idx])
    nearest = np.abs(onboarded_rotations[None] - twin_rotations[:, None]).max(axis=(2, 3)).min(axis=1)
    if len(onboarded_rotations) % k or np.any(nearest > 1e-5):
        raise ValueError(f"`predictions` were onboarded with other references than {twin.name!r}'s {k}")
    onboarded = predictions["onboarded"]
    query_latents = predictor.encode_queries(_query_crops(twin, query_idx), onboarded)
    ref_latents, ref_rotations = predictions["ref_latents"], predictions["ref_rotations"]
    chosen = _chosen_from_images(predictor, onboarded, twin, query_idx)
    return _predictions(predictor, onboarded, ref_latents, ref_rotations, query_latents, query_rotations, chosen)


def _chosen_from_images(predictor, onboarded, obj, query_idx: np.ndarray | None) -> np.ndarray | None:
    """The model's rotations (Q, 3, 3) of ``obj``'s query crops (:func:`_query_crops`) where the predictor has
    ``query_mask_choices`` (each query encoded at several powers: ``Predictor.predict`` from the images), else
    None, without touching the images (an object given as latents may have none)."""
    if not predictor.query_mask_choices:
        return None
    return predictor.predict(onboarded, _query_crops(obj, query_idx))


def _split(obj, k: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(reference indices (k,) into the pool by FPS, query indices into the pool or None where the
    queries are separate, query rotations (Q, 3, 3) float32) of an ObjectViews or EvalObject."""
    _, pool, queries = pool_and_queries(obj)
    if queries is None:
        ref_idx, query_idx = split_references(pool.rotations, k)
        return ref_idx, query_idx, np.asarray(pool.rotations[query_idx], np.float32)
    ref_idx = rotations.farthest_point_sampling(pool.rotations, k, start=0)
    return ref_idx, None, np.asarray(queries.rotations, np.float32)


def _query_crops(obj, query_idx: np.ndarray | None) -> np.ndarray:
    """The query images (Q, S, S, 3) of an ObjectViews or EvalObject, given :func:`_split`'s query indices."""
    query_images = query_images_of(obj)
    if query_images is None:
        query_images = pool_and_queries(obj)[1].images
    return query_images if query_idx is None else query_images[query_idx]


def _predictions(predictor, onboarded, ref_latents, ref_rotations, query_latents, query_rotations, model=None) -> dict:
    """Every method's predictions; ``model`` (Q, 3, 3): the model's, where already predicted from the images."""
    stats = predictor.latent_stats
    out = {
        "onboarded": onboarded,
        "ref_latents": ref_latents,
        "ref_rotations": ref_rotations,
        "query_rotations": query_rotations,
        "oracle": np.asarray(_oracle(ref_rotations, query_rotations)),
        "latent_nn": np.asarray(_latent_nn(ref_latents, ref_rotations, query_latents, stats["mean"], stats["std"])),
    }
    if RETRIEVAL in methods_of(predictor):
        regressed, scores = predictor.predict_latents(onboarded, query_latents, return_scores=True)
        out[RETRIEVAL] = predictor.retrieve(onboarded, scores)
    elif model is None:
        regressed = predictor.predict_latents(onboarded, query_latents)
    out["model"] = regressed if model is None else model
    return out


def query_errors(predictor, predictions: dict, obj) -> dict:
    """One object's entry of :func:`per_query_errors` at one K, from :func:`object_predictions` output for
    ``obj``: ``{method: (Q,) float64 degrees}``, and ``"symmetry_aware"`` where ``obj`` is symmetric."""
    errors = {
        m: np.asarray(angular_errors_deg(predictions[m], predictions["query_rotations"]), np.float64)
        for m in methods_of(predictor)
    }
    symmetries = object_symmetries(obj)
    if symmetries is not None:
        errors["symmetry_aware"] = symmetry_aware_errors(predictions, symmetries)
    return errors


def per_query_errors(
    predictor,
    objects,
    refs_list,
    inplane_aug: str | None = None,
    progress: bool = False,
    latents=None,
    onboard_symmetries: bool = False,
    on_predictions=None,
    extra_views=None,
) -> dict:
    """Angular errors (degrees) of every query: ``{K: {object name: {method: (Q,) float64}}}``; a
    symmetric object's entry also holds ``"symmetry_aware": {method: (Q,)}`` (:data:`SYMMETRY_AWARE`).

    ``objects``: a sequence of ``ObjectViews`` (references by FPS, the other views are queries) or
    :class:`EvalObject` (separate reference pool and queries); ``inplane_aug``: the in-plane
    policy (None: the predictor's); ``latents``: optional precomputed ``(pool latents, query latents
    or None)`` per object (then ``images`` may be None, unless the references are rolled);
    ``onboard_symmetries``: see :func:`object_predictions`; ``on_predictions``: None or a callable
    ``(object name, K, object_predictions output)``, called once per object and K (to keep what a
    figure needs without predicting again); ``extra_views``: None or ``{object name: ObjectViews}``, views
    to adapt on (see :func:`object_predictions`), one for every object.
    """
    refs_list = check_inputs(objects, refs_list)
    if latents is not None and len(latents) != len(objects):
        raise ValueError(f"`latents` must have one entry per object, got {len(latents)} for {len(objects)}")
    names = [pool_and_queries(obj)[0] for obj in objects]
    missing = [name for name in names if extra_views is not None and name not in extra_views]
    if missing:
        raise ValueError(f"`extra_views` has none of object(s) {', '.join(map(repr, missing))}")
    errors = {k: {} for k in refs_list}
    for number, (name, obj) in enumerate(zip(names, objects)):
        extra = None if extra_views is None else extra_views[name]
        with_masks = onboards_with_masks(predictor, obj)
        if latents is not None:
            object_latents = latents[number]
        elif with_masks:
            object_latents = None  # encoded again for each K, behind an adapted segmenter where there is one
        else:
            object_latents = encode_object(predictor, obj)
        if extra is not None and not with_masks:
            extra = encoded_extra_views(predictor, extra)  # once, for every K
        for k in refs_list:
            out = object_predictions(predictor, obj, k, inplane_aug, object_latents, onboard_symmetries, extra)
            if on_predictions is not None:
                on_predictions(name, k, out)
            errors[k][name] = query_errors(predictor, out, obj)
        if progress:
            print(f"  [{number + 1}/{len(objects)}] {name}", file=sys.stderr, flush=True)
    return errors


def summarize(errors: dict) -> dict:
    """The ``refs`` part of results.json from :func:`per_query_errors` output."""
    refs = {}
    for k, by_object in errors.items():
        per_object = {}
        methods = [m for m in ALL_METHODS if m in next(iter(by_object.values()))]
        for name, errs in by_object.items():
            aware = errs.get("symmetry_aware", {m: errs[m] for m in SYMMETRY_AWARE})
            per_object[name] = {
                "queries": int(len(errs["model"])),
                "symmetric": "symmetry_aware" in errs,
                **{m: metrics(errs[m]) for m in methods},
                "symmetry_aware": {m: metrics(aware[m]) for m in SYMMETRY_AWARE},
            }
        refs[str(k)] = {
            **{m: average_metrics([o[m] for o in per_object.values()]) for m in methods},
            "symmetry_aware": {
                m: average_metrics([o["symmetry_aware"][m] for o in per_object.values()]) for m in SYMMETRY_AWARE
            },
            "per_object": per_object,
        }
    return refs


def evaluate_objects(
    predictor,
    objects,
    refs_list,
    inplane_aug: str | None = None,
    progress: bool = False,
    latents=None,
    on_predictions=None,
) -> dict:
    """``{"encoder", "inplane_aug", "objects", "refs"}`` as in results.json (see ``effgrot_jax.evaluate``);
    ``on_predictions`` as in :func:`per_query_errors`."""
    errors = per_query_errors(
        predictor, objects, refs_list, inplane_aug, progress, latents, on_predictions=on_predictions
    )
    return results_of_errors(predictor, errors, inplane_aug)


def results_of_errors(predictor, errors: dict, inplane_aug: str | None = None) -> dict:
    """:func:`evaluate_objects`'s output from the :func:`per_query_errors` of its objects (gathered
    object by object, e.g. by a run that resumes)."""
    return {
        "encoder": predictor.encoder_name,
        "inplane_aug": predictor.inplane_policy(inplane_aug),
        "objects": len(next(iter(errors.values()))),
        "refs": summarize(errors),
    }


def format_table(results: dict) -> str:
    """The object-averaged metrics of every K and method as a plain-text table; where any object is
    symmetric, also the symmetry-aware rows (``model~sym``, ``oracle~sym``, ``latent_nn~sym``) and, per symmetric
    object, its Acc@15 plain and symmetry-aware."""
    header = f"{'refs':>5} {'method':<11}" + "".join(f"{m:>11}" for m in METRICS)
    lines = [header, "-" * len(header)]
    symmetric = sorted(
        {name for entry in results["refs"].values() for name, o in entry["per_object"].items() if o.get("symmetric")}
    )
    for k, entry in results["refs"].items():
        rows = [(m, entry[m]) for m in ALL_METHODS if m in entry]
        if symmetric:
            rows += [(f"{m}~sym", entry["symmetry_aware"][m]) for m in SYMMETRY_AWARE]
        lines += [f"{k:>5} {label:<11}" + "".join(f"{row[m]:>11.2f}" for m in METRICS) for label, row in rows]
    if symmetric:
        lines += ["", f"symmetric objects ({len(symmetric)}): Acc@15 plain / symmetry-aware"]
        for name in symmetric:
            cells = [
                f"K={k}: model {e['per_object'][name]['model']['acc15']:.1f} / "
                f"{e['per_object'][name]['symmetry_aware']['model']['acc15']:.1f}, oracle "
                f"{e['per_object'][name]['oracle']['acc15']:.1f} / {e['per_object'][name]['symmetry_aware']['oracle']['acc15']:.1f}"
                for k, e in results["refs"].items()
            ]
            lines.append(f"  {name}: " + "; ".join(cells))
    return "\n".join(lines)
