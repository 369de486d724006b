"""One rotation per query from a regression and retrieval scores: the regression, the retrieval, or both.

Per query the net regresses a rotation ``R`` (Q, 3, 3); the K references get scores (Q, K): a
retrieval head's (model.py), or for a net without one the latent nearest neighbour's
(``baselines.latent_scores``: the ranking of ``baselines.latent_nearest_neighbour``). ``estimate`` picks how they become the answer:

- ``"regression"``: ``R`` (the default);
- ``"retrieval"``: the rotation of the top-scored reference;
- ``"top3_by_regression"``: of the three top-scored references, the one nearest ``R``
  (retrieval proposes, regression disambiguates);
- ``"snapped"``: the top-scored reference among those within ``SNAP_DEG`` of ``R``; ``R`` where none is;
- ``"dense_retrieval"``: retrieval where the references are dense, the regression elsewhere. A
  retrieved rotation is at best as near as the nearest reference, so retrieval can only win where
  references are close together: where the median angle from a reference to its nearest other
  reference is at most ``DENSE_DEG`` (64 FPS references on the tabletop band give 15-18 deg, 32
  give 25-30, and 64 over the whole sphere 28-30; experiments/RESULTS.md, "Session 7");
- ``"checked_regression"``: the regression, overruled by the retrieval where the references are dense
  and the two disagree by more than ``OVERRULE_DEG``. Where a dense reference set has nothing that
  looks like the query near the regressed rotation, the regression is the one that is lost (on shapes
  unlike the training objects); where they agree, the regression is the finer of the two.

Which one suits an object can be checked where it has labelled views besides its references (renders
of its mesh): :func:`chosen_on_labelled` keeps an estimate only where it is right on as many of them as
the regression is (``Predictor.onboard`` with ``extra_images`` does this per object, on extra views held
out of adaptation, where :func:`differs_from_regression`).

The estimates are pure and jittable. Are your references dense? ``python -m effgrot_jax.estimates DATA``
prints their spacing over a data_gen folder's objects.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from effgrot_jax import rotations, symmetry

ESTIMATES = ("regression", "retrieval", "top3_by_regression", "snapped", "dense_retrieval", "checked_regression")
SNAP_DEG = 30.0
DENSE_DEG = 20.0
OVERRULE_DEG = 30.0  # twice Acc@15's threshold: the two answers cannot both be right
RIGHT_DEG = 15.0  # Acc@15's threshold: what counts as right on labelled views (chosen_on_labelled)


def reference_spacing_deg(ref_rotations: jax.Array) -> jax.Array:
    """Median over viewpoints of references (K, 3, 3) of the angle to the nearest other viewpoint,
    degrees (); inf where there is one viewpoint. References sharing a camera axis are in-plane rolls
    of one view (inplane.py): they are one viewpoint, the first of them, so rolled references are as
    dense as the views they were rolled from."""
    angles = rotations.geodesic_angle_deg(ref_rotations[:, None], ref_rotations[None])
    axes = ref_rotations[:, 2, :]  # each camera's viewing axis in object coordinates
    same_axis = axes @ axes.T > 1.0 - 1e-6  # within about 0.1 deg, the diagonal included
    k = ref_rotations.shape[0]
    first = ~jnp.any(same_axis & (jnp.arange(k)[None, :] < jnp.arange(k)[:, None]), axis=1)  # (K,)
    nearest = jnp.min(jnp.where(same_axis | ~first[None, :], jnp.inf, angles), axis=-1)
    return jnp.nanmedian(jnp.where(first, nearest, jnp.nan))


def is_dense(ref_rotations: jax.Array) -> jax.Array:
    """Whether references (K, 3, 3) are dense enough for retrieval to answer: spacing <= ``DENSE_DEG``."""
    return reference_spacing_deg(ref_rotations) <= DENSE_DEG


def check_estimate(estimate: str) -> None:
    """Raises ValueError for an unknown estimate."""
    if estimate not in ESTIMATES:
        raise ValueError(f"`estimate` must be one of {ESTIMATES}, got {estimate!r}")


def uses_scores(estimate: str) -> bool:
    """Whether ``estimate`` needs the references' scores (every one but the regression)."""
    check_estimate(estimate)
    return estimate != "regression"


def combine(estimate: str, regressed: jax.Array, scores: jax.Array, ref_rotations: jax.Array) -> jax.Array:
    """Regressed rotations (Q, 3, 3), retrieval scores (Q, K), reference rotations (K, 3, 3) -> (Q, 3, 3)."""
    if estimate == "regression":
        return regressed
    if estimate == "retrieval":
        return ref_rotations[jnp.argmax(scores, axis=-1)]
    if estimate == "top3_by_regression":
        _, top = jax.lax.top_k(scores, min(3, scores.shape[-1]))  # (Q, 3)
        candidates = ref_rotations[top]  # (Q, 3, 3, 3)
        angles = rotations.geodesic_angle_deg(candidates, regressed[:, None])
        return jnp.take_along_axis(candidates, jnp.argmin(angles, axis=-1)[:, None, None, None], axis=1)[:, 0]
    if estimate == "snapped":
        near = rotations.geodesic_angle_deg(regressed[:, None], ref_rotations[None]) < SNAP_DEG  # (Q, K)
        chosen = ref_rotations[jnp.argmax(jnp.where(near, scores, -jnp.inf), axis=-1)]
        return jnp.where(jnp.any(near, axis=-1)[:, None, None], chosen, regressed)
    if estimate == "dense_retrieval":
        return jnp.where(is_dense(ref_rotations), combine("retrieval", regressed, scores, ref_rotations), regressed)
    if estimate == "checked_regression":
        retrieved = combine("retrieval", regressed, scores, ref_rotations)
        disagree = rotations.geodesic_angle_deg(regressed, retrieved) > OVERRULE_DEG  # (Q,)
        overruled = disagree & is_dense(ref_rotations)
        return jnp.where(overruled[:, None, None], retrieved, regressed)
    raise ValueError(f"`estimate` must be one of {ESTIMATES}, got {estimate!r}")


def differs_from_regression(estimate: str, ref_rotations) -> bool:
    """Whether ``estimate`` can answer otherwise than the regression with references (K, 3, 3): the
    retrieval-checked estimates only where the references are dense."""
    if not uses_scores(estimate):
        return False
    if estimate in ("dense_retrieval", "checked_regression"):
        return bool(is_dense(jnp.asarray(ref_rotations, jnp.float32)))
    return True


def chosen_on_labelled(estimate: str, regressed, scores, ref_rotations, true_rotations, symmetries=None) -> str:
    """``estimate``, or ``"regression"`` where that is right (under ``RIGHT_DEG``) on more of N labelled
    views: their regressed rotations (N, 3, 3), scores (N, K), the references' rotations (K, 3, 3) and the
    views' true rotations (N, 3, 3); with the object's ``symmetries`` (S, 3, 3), right up to them. Ties keep
    ``estimate``. Not jittable: it returns a name."""
    if not uses_scores(estimate):
        return estimate
    combined = combine(estimate, jnp.asarray(regressed), jnp.asarray(scores), jnp.asarray(ref_rotations))
    if symmetries is None:
        error = lambda R: np.asarray(rotations.geodesic_angle_deg(R, jnp.asarray(true_rotations)))  # noqa: E731
    else:
        error = lambda R: symmetry.symmetric_error_deg(R, true_rotations, symmetries)  # noqa: E731
    right = lambda R: int(np.sum(error(np.asarray(R)) < RIGHT_DEG))  # noqa: E731
    return "regression" if right(regressed) > right(combined) else estimate


def main(argv=None) -> None:
    """Prints the reference spacing of FPS references over a data_gen folder's objects: are they dense?"""
    import argparse  # the command line's imports stay here

    from effgrot_jax import protocol
    from effgrot_jax.datasets import renders
    from effgrot_jax.validation import parse_counts

    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.estimates", description=main.__doc__)
    parser.add_argument("data", help="a data_gen render folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--refs", default="16,32,64", help="reference counts")
    parser.add_argument("--max-objects", type=int, default=None, help="the first N objects of the split")
    args = parser.parse_args(argv)
    dataset = renders.open_renders(args.data)
    names = list(dataset.object_names(args.split))[: args.max_objects]
    if not names:
        raise SystemExit(f"error: {args.data} has no objects in its {args.split!r} split")
    view_rotations = [dataset.load(name).rotations for name in names]
    for k in parse_counts(args.refs, "--refs"):
        spacing = [
            float(reference_spacing_deg(jnp.asarray(r[protocol.split_references(r, k)[0]], jnp.float32)))
            for r in view_rotations
        ]
        print(
            f"K={k}: median reference spacing over {len(names)} objects: min {min(spacing):.1f}, "
            f"median {np.median(spacing):.1f}, max {max(spacing):.1f} deg (dense_retrieval retrieves at <= {DENSE_DEG:g})"
        )


if __name__ == "__main__":
    main()
