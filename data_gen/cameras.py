"""Camera sampling and projection, in the project's convention.

``R`` is the object-to-camera rotation in OpenCV camera axes (x right, y down, z forward):
``x_cam = R @ x_obj + t`` (BOP's ``cam_R_m2c``). Cameras sit on a sphere around the object's
centre (the origin of the normalised mesh) and look at it. Pixel coordinates follow OpenCV:
pixel ``(i, j)`` has its centre at ``u = j, v = i``.

Numpy only (no JAX): this runs inside the render workers.
"""

from __future__ import annotations

import numpy as np

# The object axis that points "up" for elevation: a z-up object seen from elevation 90 is seen
# from above. ShapeNet and glTF meshes are y-up (`--up-axis y`).
_UP_AXES = {"x": np.array([1.0, 0.0, 0.0]), "y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}

# pyrender cameras are OpenGL-style (looking down -z, y up): flip y and z of the OpenCV axes.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def look_at(centres: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Object-to-camera rotations (V, 3, 3) of cameras at ``centres`` (V, 3) looking at the origin.

    The image's up direction is the projection of ``up`` (3,); straight above or below the
    object (``centres`` parallel to ``up``) a fixed perpendicular axis takes its place.
    """
    forward = -centres / np.linalg.norm(centres, axis=-1, keepdims=True)
    right = np.cross(forward, up)
    norm = np.linalg.norm(right, axis=-1, keepdims=True)
    fallback_up = np.roll(up, 1)  # perpendicular to any coordinate axis `up`
    degenerate = norm[:, 0] < 1e-6
    if np.any(degenerate):
        right[degenerate] = np.cross(forward[degenerate], fallback_up)
        norm[degenerate] = np.linalg.norm(right[degenerate], axis=-1, keepdims=True)
    right = right / norm
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def roll_matrices(angles_rad: np.ndarray) -> np.ndarray:
    """Rotations about the camera's optical axis (V,) -> (V, 3, 3); a roll maps R -> roll @ R."""
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    zeros, ones = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, zeros], -1), np.stack([s, c, zeros], -1), np.stack([zeros, zeros, ones], -1)], -2)


def sample_views(
    rng: np.random.Generator,
    num_views: int,
    elevation_deg: tuple[float, float] = (-10.0, 80.0),
    roll_deg: float = 0.0,
    distance: float = 3.0,
    distance_jitter: float = 0.1,
    up_axis: str = "z",
) -> tuple[np.ndarray, np.ndarray]:
    """Random cameras around the origin: (R (V, 3, 3), t (V, 3)), float64.

    Azimuth uniform; elevation uniform on the sphere's area between the two limits (sin(el)
    uniform); roll uniform in +-``roll_deg``; distance uniform in ``distance * (1 +- jitter)``.
    """
    lo, hi = np.deg2rad(elevation_deg[0]), np.deg2rad(elevation_deg[1])
    azimuth = rng.uniform(0.0, 2.0 * np.pi, num_views)
    elevation = np.arcsin(rng.uniform(np.sin(lo), np.sin(hi), num_views))
    roll = np.deg2rad(rng.uniform(-roll_deg, roll_deg, num_views))
    dist = distance * (1.0 + rng.uniform(-distance_jitter, distance_jitter, num_views))
    # Directions in a z-up frame, then carried to the object's up axis.
    dirs = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1)
    up = _UP_AXES[up_axis]
    z_up_to_object = {
        "z": np.eye(3),
        "y": np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0.0]]),
        "x": np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0.0]]),
    }[up_axis]
    centres = (dirs @ z_up_to_object.T) * dist[:, None]
    R = roll_matrices(roll) @ look_at(centres, up)
    t = -np.einsum("vij,vj->vi", R, centres)
    return R, t


def intrinsics(render_size: int, min_distance: float, fill: float = 0.9) -> np.ndarray:
    """Pinhole K (3, 3) for a square render in which the unit sphere, seen from ``min_distance``,
    spans ``fill`` of the image width. Principal point at the image centre (OpenCV pixels)."""
    if min_distance <= 1.0:
        raise ValueError(f"camera distance must stay above 1 (the unit sphere), got a minimum of {min_distance}")
    half_angle = np.arcsin(1.0 / min_distance)
    focal = fill * 0.5 * render_size / np.tan(half_angle)
    centre = (render_size - 1) / 2.0
    return np.array([[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]])


def gl_camera_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """pyrender camera-to-world pose (4, 4) of the OpenCV camera (R (3, 3), t (3,)); world = object."""
    pose = np.eye(4)
    pose[:3, :3] = R.T
    pose[:3, 3] = -R.T @ t
    return pose @ _CV_TO_GL


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates (V, N, 2) of object points (N, 3) in views R (V, 3, 3), t (V, 3), K (V, 3, 3)."""
    cam = np.einsum("vij,nj->vni", R, points) + t[:, None, :]
    pix = np.einsum("vij,vnj->vni", K, cam)
    return pix[..., :2] / pix[..., 2:3]


def to_crop(uv: np.ndarray, crop_box: np.ndarray, size: int) -> np.ndarray:
    """Full-render pixel coordinates (V, N, 2) -> crop pixel coordinates, both OpenCV-style.

    ``crop_box`` (V, 4) is ``[x0, y0, x1, y1]`` in pixel edges: the crop holds render pixels
    ``x0 .. x1 - 1``, resized to ``size`` x ``size``.
    """
    x0, y0, x1, y1 = (crop_box[:, None, k] for k in range(4))
    u = (uv[..., 0] + 0.5 - x0) * size / (x1 - x0) - 0.5
    v = (uv[..., 1] + 0.5 - y0) * size / (y1 - y0) - 0.5
    return np.stack([u, v], -1)
