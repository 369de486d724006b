"""Camera conventions: the project's rotation written the way other tools write it, and back.

The project's rotation (``opencv``, the default everywhere) is BOP's ``cam_R_m2c``: the
object-to-camera rotation in OpenCV camera axes (x right, y down, z forward into the scene),
``x_cam = R @ x_obj + t``, pixel ``u = fx x/z + cx``, ``v = fy y/z + cy``. The others, with the
object's frame as the world frame:

- ``opengl``: object-to-camera (model-view) rotation in OpenGL camera axes (x right, y up, z
  backward; the camera looks down -z): ``R_gl = F @ R`` with ``F = diag(1, -1, -1)``.
- ``blender``: the camera's rotation in the world (Blender's ``camera.matrix_world``, NeRF's
  ``transform_matrix``): camera-to-world, OpenGL camera axes: ``R_bl = (F @ R)^T``.
- ``pytorch3d``: PyTorch3D's world-to-view ``R`` for row vectors (``X_view = X_world @ R + T``),
  view axes x left, y up, z forward: ``R_p3d = R^T @ P`` with ``P = diag(-1, -1, 1)``.
- ``colmap``: COLMAP's world-to-camera rotation in OpenCV axes (``images.txt`` stores it as the
  quaternion ``QW QX QY QZ``): the same matrix as ``opencv``.

Translations convert with :func:`to_opencv_pose` / :func:`from_opencv_pose` (``blender``'s is the
camera centre in the world). Quaternions are (w, x, y, z), Hamilton, ``w >= 0``. Numpy only.
"""

from __future__ import annotations

import numpy as np

CONVENTIONS = ("opencv", "opengl", "blender", "pytorch3d", "colmap")
DEFAULT = "opencv"
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes <-> OpenGL camera axes
_FLIP_XY = np.diag([-1.0, -1.0, 1.0])  # OpenCV camera axes <-> PyTorch3D view axes


def check_convention(convention: str) -> str:
    if convention not in CONVENTIONS:
        raise ValueError(f"`convention` must be one of {', '.join(CONVENTIONS)}, got {convention!r}")
    return convention


def _transpose(R: np.ndarray) -> np.ndarray:
    return np.swapaxes(R, -1, -2)


def from_opencv(R, convention: str) -> np.ndarray:
    """Project rotations (..., 3, 3) written in ``convention``, float64."""
    R = np.asarray(R, np.float64)
    check_convention(convention)
    if convention == "opengl":
        return _FLIP_YZ @ R
    if convention == "blender":
        return _transpose(_FLIP_YZ @ R)
    if convention == "pytorch3d":
        return _transpose(R) @ _FLIP_XY
    return R.copy()


def to_opencv(R, convention: str) -> np.ndarray:
    """Rotations (..., 3, 3) written in ``convention`` as project (OpenCV object-to-camera) rotations."""
    R = np.asarray(R, np.float64)
    check_convention(convention)
    if convention == "opengl":
        return _FLIP_YZ @ R
    if convention == "blender":
        return _FLIP_YZ @ _transpose(R)
    if convention == "pytorch3d":
        return _FLIP_XY @ _transpose(R)
    return R.copy()


def from_opencv_pose(R, t, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """A project pose (R (..., 3, 3), t (..., 3)) as ``convention`` writes it: (rotation, translation)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    out = from_opencv(R, convention)
    if convention == "opengl":
        return out, t @ _FLIP_YZ
    if convention == "blender":  # the camera centre in the world, -R^T t
        return out, -np.einsum("...ji,...j->...i", R, t)
    if convention == "pytorch3d":
        return out, t @ _FLIP_XY
    return out, t.copy()


def to_opencv_pose(R, t, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`from_opencv_pose`."""
    R_cv = to_opencv(R, convention)
    t = np.asarray(t, np.float64)
    if convention == "opengl":
        return R_cv, t @ _FLIP_YZ
    if convention == "blender":
        return R_cv, -np.einsum("...ij,...j->...i", R_cv, t)
    if convention == "pytorch3d":
        return R_cv, t @ _FLIP_XY
    return R_cv, t.copy()


def quaternion_to_matrix(q) -> np.ndarray:
    """Quaternions (..., 4) as (w, x, y, z) -> rotations (..., 3, 3), float64; normalises ``q``.

    Raises ValueError for a (near-)zero quaternion."""
    q = np.asarray(q, np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if q.shape[-1:] != (4,) or np.any(norm < 1e-6):
        raise ValueError(f"quaternions must be (..., 4) (w, x, y, z) with non-zero norm, got {q.tolist()}")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(R) -> np.ndarray:
    """Rotations (..., 3, 3) -> unit quaternions (..., 4) as (w, x, y, z) with ``w >= 0``, float64.

    The matrix ``4 q q^T`` is read off ``R``; its row with the largest diagonal (the largest
    component, well away from zero) gives ``q``: accurate at any angle.
    """
    m = np.asarray(R, np.float64)
    trace = np.trace(m, axis1=-2, axis2=-1)
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    sx, sy, sz = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    xy, xz, yz = m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2]
    outer = np.stack(
        [  # 4 q_i q_j for i, j in (w, x, y, z)
            np.stack([1 + trace, sx, sy, sz], -1),
            np.stack([sx, 1 + 2 * d0 - trace, xy, xz], -1),
            np.stack([sy, xy, 1 + 2 * d1 - trace, yz], -1),
            np.stack([sz, xz, yz, 1 + 2 * d2 - trace], -1),
        ],
        -2,
    )
    pivot = np.argmax(np.diagonal(outer, axis1=-2, axis2=-1), axis=-1)[..., None, None]
    row = np.take_along_axis(outer, np.broadcast_to(pivot, outer.shape[:-2] + (1, 4)), axis=-2)[..., 0, :]
    q = row / np.linalg.norm(row, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)
