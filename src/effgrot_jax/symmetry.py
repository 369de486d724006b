"""Object symmetries (BOP's ``models_info.json``) and the symmetry-aware rotation error.

A symmetry ``S`` of an object maps it onto itself (``x -> S x`` in the object frame), so the poses
``R`` and ``R @ S`` look the same and neither answer is wrong. BOP lists them per object as

    "symmetries_discrete":   [[16 floats: a 4x4 transform, row-major], ...]
    "symmetries_continuous": [{"axis": [3 floats], "offset": [3 floats]}, ...]

The group used here (as the BOP toolkit builds it): the identity and every discrete symmetry,
each composed with the continuous ones sampled every ``step_deg`` about their axes (angle 0
included). Only the rotation part matters for a rotation error; translations and offsets are
ignored. The symmetry-aware error of a prediction is ``min_S angle(R_pred, R_gt @ S)``.
"""

from __future__ import annotations

import numpy as np

DEFAULT_STEP_DEG = 1.0
KEYS = ("symmetries_discrete", "symmetries_continuous")  # what a models_info.json entry says of them


def axis_rotations(axis, angles_rad: np.ndarray) -> np.ndarray:
    """Rotations (A, 3, 3) by ``angles_rad`` (A,) about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angles_rad)[:, None, None], np.cos(angles_rad)[:, None, None]
    return np.eye(3) + s * skew + (1.0 - c) * (skew @ skew)


def is_symmetric(model_info: dict) -> bool:
    """Whether a ``models_info.json`` entry lists any symmetry."""
    return any(bool(model_info.get(key)) for key in KEYS)


def group_or_none(model_info: dict, step_deg: float = DEFAULT_STEP_DEG, name: str = "object") -> np.ndarray | None:
    """:func:`symmetry_rotations` of an entry that lists symmetries, None for one that lists none."""
    return symmetry_rotations(model_info, step_deg, name) if is_symmetric(model_info) else None


def symmetry_rotations(model_info: dict, step_deg: float = DEFAULT_STEP_DEG, name: str = "object") -> np.ndarray:
    """The rotations (S, 3, 3) float64 of an object's symmetry group, the identity first.

    ``model_info``: the object's ``models_info.json`` entry; ``name`` names it in errors.
    """
    if not step_deg > 0:
        raise ValueError(f"`step_deg` must be positive, got {step_deg}")
    discrete = [np.eye(3)]
    for i, sym in enumerate(model_info.get("symmetries_discrete") or []):
        matrix = np.asarray(sym, np.float64)
        if matrix.size != 16:
            raise ValueError(f"{name}: symmetries_discrete[{i}] must hold 16 numbers (a 4x4 matrix), got {matrix.size}")
        rotation = matrix.reshape(4, 4)[:3, :3]
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3):
            raise ValueError(f"{name}: symmetries_discrete[{i}] has no rotation in its upper-left 3x3 block")
        discrete.append(rotation)
    continuous = [np.eye(3)[None]]
    for i, sym in enumerate(model_info.get("symmetries_continuous") or []):
        axis = np.asarray(sym.get("axis", ()), np.float64) if isinstance(sym, dict) else np.zeros(0)
        if axis.shape != (3,) or np.linalg.norm(axis) < 1e-9:
            raise ValueError(f"{name}: symmetries_continuous[{i}] needs a non-zero 3-vector 'axis'")
        count = int(np.ceil(360.0 / step_deg))
        continuous.append(axis_rotations(axis / np.linalg.norm(axis), np.arange(count) * (2.0 * np.pi / count)))
    # One sampled continuous group about one axis is the usual case; several axes (a sphere) compose.
    sampled = continuous[0]
    for group in continuous[1:]:
        sampled = np.einsum("aij,bjk->abik", group, sampled).reshape(-1, 3, 3)
    return np.einsum("aij,bjk->baik", sampled, np.stack(discrete)).reshape(-1, 3, 3)


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle (...) in degrees, the atan2 form of ``rotations.geodesic_angle``, numpy float64."""
    rel = np.swapaxes(R1, -1, -2) @ R2
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]], -1
    )
    return np.rad2deg(np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), np.clip(cos, -1.0, 1.0)))


def symmetric_error_deg(R_pred, R_gt, symmetries) -> np.ndarray:
    """``min_S angle(R_pred, R_gt @ S)`` in degrees (Q,), for R_pred, R_gt (Q, 3, 3), symmetries (S, 3, 3)."""
    R_pred, R_gt = np.asarray(R_pred, np.float64), np.asarray(R_gt, np.float64)
    symmetries = np.asarray(symmetries, np.float64)
    if R_pred.shape != R_gt.shape or R_pred.shape[-2:] != (3, 3) or R_pred.ndim != 3:
        raise ValueError(f"`R_pred` {R_pred.shape} and `R_gt` {R_gt.shape} must both be (Q, 3, 3)")
    if symmetries.ndim != 3 or symmetries.shape[1:] != (3, 3):
        raise ValueError(f"`symmetries` must be (S, 3, 3), got {symmetries.shape}")
    rel = np.swapaxes(R_pred, -1, -2) @ R_gt  # angle(R_pred, R_gt S) grows as trace(rel S) falls
    best = np.argmax(np.einsum("qij,sji->qs", rel, symmetries), axis=1)
    return _angle_deg(R_pred, R_gt @ symmetries[best])


def nearest_reference(ref_rotations, query_rotations, symmetries) -> np.ndarray:
    """The symmetry-aware oracle: per query (Q, 3, 3) the reference rotation (of K, 3, 3) nearest to
    it under ``min_S angle(R_ref, R_query @ S)``; returns (Q, 3, 3) float32."""
    refs = np.asarray(ref_rotations, np.float64)
    queries = np.asarray(query_rotations, np.float64)
    symmetries = np.asarray(symmetries, np.float64)
    # trace(R_ref^T R_query S), largest where the angle is smallest.
    rel = np.einsum("kji,qjl->qkil", refs, queries)
    closeness = np.einsum("qkil,sli->qks", rel, symmetries).max(axis=2)
    return refs[np.argmax(closeness, axis=1)].astype(np.float32)


def canonical_rotations(rotations, symmetries) -> np.ndarray:
    """Each rotation (N, 3, 3) replaced by its equivalent ``R @ S`` nearest the identity, S among
    ``symmetries`` (S, 3, 3); float32. Views that look alike then carry nearby labels, where the
    labels as given jump between equivalents (a lego brick's views a quarter turn apart look the
    same and carry rotations 90 degrees apart), so a net onboarded on them reads one consistent
    answer instead of averaging several."""
    rotations = np.asarray(rotations, np.float64)
    symmetries = np.asarray(symmetries, np.float64)
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3):
        raise ValueError(f"`rotations` must be (N, 3, 3), got {rotations.shape}")
    if symmetries.ndim != 3 or symmetries.shape[1:] != (3, 3):
        raise ValueError(f"`symmetries` must be (S, 3, 3), got {symmetries.shape}")
    best = np.argmax(np.einsum("nij,sji->ns", rotations, symmetries), axis=1)  # trace(R S), largest nearest I
    return (rotations @ symmetries[best]).astype(np.float32)
