"""Rotation math: the 6D representation, geodesic errors, sampling and farthest-point sampling.

Convention (used everywhere in the project): ``R`` is the object-to-camera rotation in OpenCV
camera axes (x right, y down, z forward), ``x_cam = R @ x_obj + t`` (BOP's ``cam_R_m2c``).
The 6D representation (Zhou et al. 2019) is the first two columns of ``R``, ``[R[:, 0], R[:, 1]]``.
All functions broadcast over leading axes and work under ``jit``/``vmap``/``grad`` unless they
say they are numpy-only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-8


def _safe_normalize(v: jax.Array, fallback: jax.Array) -> jax.Array:
    """Normalises ``v`` (..., 3); where its norm is ~0 returns ``fallback`` (unit, same shape)."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    degenerate = sq < _EPS
    safe_sq = jnp.where(degenerate, 1.0, sq)
    return jnp.where(degenerate, fallback, v * jax.lax.rsqrt(safe_sq))


def rot6d_to_matrix(x: jax.Array) -> jax.Array:
    """Gram-Schmidt: (..., 6) -> (..., 3, 3) rotation matrices with det +1.

    Degenerate input (a zero first column, or parallel columns) still gives a finite rotation
    and finite gradients: the missing direction is replaced by a fixed axis.
    """
    x = jnp.asarray(x)
    a1, a2 = x[..., :3], x[..., 3:6]
    ex = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], x.dtype), a1.shape)
    ey = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], x.dtype), a1.shape)
    ez = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], x.dtype), a1.shape)
    b1 = _safe_normalize(a1, ex)
    u2 = a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1
    # Fallback second axis: any unit vector orthogonal to b1 (built from whichever of ey, ez is
    # less parallel to it).
    helper = jnp.where(jnp.abs(b1[..., 1:2]) < 0.9, ey, ez)
    fallback2 = _safe_normalize(helper - jnp.sum(b1 * helper, axis=-1, keepdims=True) * b1, ez)
    b2 = _safe_normalize(u2, fallback2)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(R: jax.Array) -> jax.Array:
    """(..., 3, 3) -> (..., 6): first column then second column."""
    R = jnp.asarray(R)
    return jnp.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def geodesic_angle(R1: jax.Array, R2: jax.Array) -> jax.Array:
    """Angle of ``R1^T R2`` in radians, (..., 3, 3) x (..., 3, 3) -> (...).

    Uses ``atan2(|skew|, trace)`` form, which is accurate near 0 and pi and has finite gradients.
    """
    R1, R2 = jnp.asarray(R1), jnp.asarray(R2)
    rel = jnp.swapaxes(R1, -1, -2) @ R2
    cos = (jnp.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = jnp.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * jnp.sqrt(jnp.sum(skew * skew, axis=-1) + 1e-20)
    return jnp.arctan2(sin, jnp.clip(cos, -1.0, 1.0))


def geodesic_angle_deg(R1: jax.Array, R2: jax.Array) -> jax.Array:
    """Like :func:`geodesic_angle`, in degrees."""
    return jnp.rad2deg(geodesic_angle(R1, R2))


def accuracy_at(errors_deg, threshold_deg: float) -> float:
    """Percentage of errors strictly below ``threshold_deg`` (Acc@theta)."""
    errors_deg = np.asarray(errors_deg)
    if errors_deg.size == 0:
        raise ValueError("accuracy_at: `errors_deg` is empty")
    return float(100.0 * np.mean(errors_deg < threshold_deg))


def random_rotations(key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
    """Uniform (Haar) random rotations of shape ``shape + (3, 3)``, from unit quaternions."""
    q = jax.random.normal(key, tuple(shape) + (4,))
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return quaternion_to_matrix(q)


def quaternion_to_matrix(q: jax.Array) -> jax.Array:
    """Unit quaternions (..., 4) as (w, x, y, z) -> (..., 3, 3)."""
    w, x, y, z = jnp.moveaxis(jnp.asarray(q), -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def inplane_rotation(angle_rad) -> jax.Array:
    """Rotation by ``angle_rad`` about the camera's optical (z) axis, (...) -> (..., 3, 3).

    Rolling the camera (rotating the image) by ``a`` changes an object-to-camera rotation
    ``R`` into ``inplane_rotation(a) @ R``.
    """
    a = jnp.asarray(angle_rad, dtype=jnp.float32)
    c, s = jnp.cos(a), jnp.sin(a)
    zero, one = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack(
        [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)],
        axis=-2,
    )


def pairwise_angles_np(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Numpy geodesic angles (radians) between every pair: (N, 3, 3) x (M, 3, 3) -> (N, M)."""
    Ra, Rb = np.asarray(Ra, np.float64), np.asarray(Rb, np.float64)
    trace = np.einsum("nij,mij->nm", Ra, Rb)
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def farthest_point_sampling(rotations: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices (k,) of ``k`` rotations chosen greedily to maximise the minimum geodesic distance.

    Deterministic (numpy): starts at index ``start``; ties go to the lowest index.
    ``rotations``: (N, 3, 3).
    """
    rotations = np.asarray(rotations)
    n = rotations.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"farthest_point_sampling: k={k} must be between 1 and the number of rotations ({n})")
    dist = pairwise_angles_np(rotations, rotations)
    chosen = [start]
    min_dist = dist[start].copy()
    for _ in range(k - 1):
        nxt = int(np.argmax(min_dist))
        chosen.append(nxt)
        min_dist = np.minimum(min_dist, dist[nxt])
    return np.asarray(chosen, dtype=np.int64)


def check_rotations(R, name: str = "rotations", tol: float = 1e-3) -> np.ndarray:
    """Validates (..., 3, 3) rotation matrices; returns them as float32 numpy or raises ValueError."""
    R = np.asarray(R)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"`{name}` must have shape (..., 3, 3), got {R.shape}")
    if not np.issubdtype(R.dtype, np.floating):
        raise ValueError(f"`{name}` must be floating point, got dtype {R.dtype}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"`{name}` contains NaN or infinite values")
    R64 = R.astype(np.float64)
    ortho_err = np.abs(np.swapaxes(R64, -1, -2) @ R64 - np.eye(3)).max() if R.size else 0.0
    if ortho_err > tol:
        raise ValueError(f"`{name}` are not rotations: max |R^T R - I| = {ortho_err:.2e} > {tol}")
    if R.size and np.any(np.linalg.det(R64) < 0):
        raise ValueError(f"`{name}` contains reflections (det < 0), not rotations")
    return R.astype(np.float32)
