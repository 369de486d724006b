"""Scores that flag likely large errors without ground truth (higher = less trustworthy).

- :func:`reference_gap`: angle from the prediction to its nearest reference, in units of the
  references' own spacing (the median angle from a reference to its nearest other reference):
  a prediction far from every reference is outside their coverage (the paper's Figure 4 D).
- :func:`attention_entropy`: entropy of the last layer's attention over the references,
  divided by ``log K`` (0: one reference, 1: uniform).
- :func:`attention_spread_deg`: the attention-weighted mean angle from the prediction to the
  references' viewpoints: small when the references the query attends to agree with its answer.
- :func:`inplane_disagreement_deg`: how far the predictions for in-plane-rotated copies of the
  query, rolled back, lie from the prediction for the query itself.

``experiments/trust_scores.py`` measures which of them catches errors above 30 degrees; the
flag of ``python -m effgrot_jax.predict`` uses the winner at the model's measured threshold.
Numpy only.
"""

from __future__ import annotations

import numpy as np

from effgrot_jax import rotations

# The flag of ``python -m effgrot_jax.predict``: "not trusted" when this score exceeds the model's
# ``Predictor.flag_threshold``, the best of the candidates of experiments/trust_scores.py
# (experiments/RESULTS.md). FLAG_THRESHOLD is the default: the threshold chosen for pretrained/cpu on 10
# procedural test objects (16/32/64 FPS references and a coverage hole). Each model's own is chosen the same way.
FLAG_SCORE, FLAG_THRESHOLD = "attention_spread_deg", 44.5


def nearest_reference_angle_deg(predicted, ref_rotations) -> np.ndarray:
    """Angle (degrees) from each prediction (Q, 3, 3) to its nearest reference (K, 3, 3): (Q,)."""
    return np.rad2deg(rotations.pairwise_angles_np(predicted, ref_rotations).min(axis=1))


def reference_spacing_deg(ref_rotations) -> float:
    """Median angle (degrees) from each reference (K, 3, 3), K >= 2, to its nearest other one."""
    angles = rotations.pairwise_angles_np(ref_rotations, ref_rotations)
    if len(angles) < 2:
        raise ValueError("`ref_rotations` needs at least 2 references to have a spacing")
    np.fill_diagonal(angles, np.inf)
    return float(np.rad2deg(np.median(angles.min(axis=1))))


def reference_gap(predicted, ref_rotations) -> np.ndarray:
    """:func:`nearest_reference_angle_deg` / :func:`reference_spacing_deg`: (Q,)."""
    return nearest_reference_angle_deg(predicted, ref_rotations) / reference_spacing_deg(ref_rotations)


def attention_entropy(attention) -> np.ndarray:
    """Normalised entropy (Q,) of attention rows (Q, K) that sum to 1, K >= 2."""
    p = np.asarray(attention, np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"`attention` must be (Q, K) with K >= 2, got shape {p.shape}")
    return -np.sum(p * np.log(np.clip(p, 1e-12, None)), axis=1) / np.log(p.shape[1])


def viewpoints(ref_rotations) -> np.ndarray:
    """(K,) int: for each reference (K, 3, 3), the first reference sharing its camera axis. In-plane
    rolled copies of a view (inplane.py) are one viewpoint, as in estimates.reference_spacing_deg."""
    axes = np.asarray(ref_rotations, np.float64)[:, 2, :]  # each camera's viewing axis in object coordinates
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    same = (axes @ axes.T > 1.0 - 1e-6) | np.eye(len(axes), dtype=bool)  # within about 0.1 deg; each is its own
    return np.argmax(same, axis=1)


def attention_spread_deg(predicted, attention, ref_rotations) -> np.ndarray:
    """Sum over viewpoints of the attention (Q, K) on their references times the angle (degrees) from
    each prediction (Q, 3, 3) to the nearest of them (K, 3, 3): (Q,). A viewpoint is usually one
    reference; rolled copies of a view (:func:`viewpoints`) are one, so attention shared among them
    costs nothing where one of them agrees with the answer."""
    angles = np.rad2deg(rotations.pairwise_angles_np(predicted, ref_rotations))
    attention = np.asarray(attention, np.float64)
    groups = viewpoints(ref_rotations)
    return sum(attention[:, groups == g].sum(1) * angles[:, groups == g].min(1) for g in np.unique(groups))


def scores(predicted, attention, ref_rotations) -> dict[str, np.ndarray]:
    """Every score that needs no extra prediction, by name: (Q,) each."""
    return {
        "reference_gap": reference_gap(predicted, ref_rotations),
        "nearest_ref_deg": nearest_reference_angle_deg(predicted, ref_rotations),
        "attention_entropy": attention_entropy(attention),
        "attention_spread_deg": attention_spread_deg(predicted, attention, ref_rotations),
    }


def unroll(rolled_predictions, angles_deg) -> np.ndarray:
    """Predictions for copies of the queries rotated in-plane by ``angles_deg`` (A,) (OpenCV's sense,
    as ``inplane.rotate_inplane``), (A, Q, 3, 3), carried back to the unrotated queries."""
    roll_back = np.asarray(rotations.inplane_rotation(np.deg2rad(np.asarray(angles_deg, np.float32))))
    return np.einsum("aij,aqjk->aqik", roll_back, np.asarray(rolled_predictions, np.float32))


def inplane_disagreement_deg(predicted, rolled_predictions, angles_deg) -> np.ndarray:
    """Mean angle (degrees) between each prediction (Q, 3, 3) and the rolled-back predictions of
    its in-plane-rotated copies (A, Q, 3, 3): (Q,)."""
    back = unroll(rolled_predictions, angles_deg)
    predicted = np.broadcast_to(np.asarray(predicted, np.float32), back.shape)
    return np.mean(np.asarray(rotations.geodesic_angle_deg(predicted, back), np.float64), axis=0)
