"""Viewing-sphere figures: where the references, the ground truth and the predictions look from.

A rotation R (object to OpenCV camera) with the object in front of the camera puts the camera,
in object coordinates, on the ray ``-R^T e_z = -R[2, :]``; that unit vector is the viewpoint
plotted here (in-plane roll does not move it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def viewpoints(rotations_) -> np.ndarray:
    """Unit camera directions (N, 3) in object coordinates of rotations (N, 3, 3)."""
    return -np.asarray(rotations_, np.float64)[:, 2, :]


def azimuth_elevation(points: np.ndarray, up_axis: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Degrees: azimuth in (-180, 180] around ``up_axis``, elevation in [-90, 90] from its equator."""
    a, b = [i for i in range(3) if i != up_axis]
    azimuth = np.degrees(np.arctan2(points[:, b], points[:, a]))
    elevation = np.degrees(np.arcsin(np.clip(points[:, up_axis], -1.0, 1.0)))
    return azimuth, elevation


def plot_viewing_sphere(ref_rotations, gt_rotations, pred_rotations, path, title: str = "", up_axis: int = 2) -> Path:
    """Writes a PNG: a 3D viewing sphere and its azimuth/elevation map, with references (grey),
    ground truth (green) and predictions (red), a line from each ground truth to its prediction.

    ``ref_rotations`` (K, 3, 3); ``gt_rotations``, ``pred_rotations`` (Q, 3, 3).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refs, gts, preds = (viewpoints(r) for r in (ref_rotations, gt_rotations, pred_rotations))
    if len(gts) != len(preds):
        raise ValueError(f"`gt_rotations` ({len(gts)}) and `pred_rotations` ({len(preds)}) must have the same count")
    fig = plt.figure(figsize=(11, 5))
    ax3d = fig.add_subplot(1, 2, 1, projection="3d")
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi, 13))
    ax3d.plot_wireframe(np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="0.85", linewidth=0.5)
    ax3d.scatter(*refs.T, c="0.35", s=14, label="references")
    ax3d.scatter(*gts.T, c="tab:green", s=18, label="ground truth")
    ax3d.scatter(*preds.T, c="tab:red", s=18, marker="x", label="prediction")
    for g, p in zip(gts, preds):
        ax3d.plot(*np.stack([g, p]).T, color="tab:red", linewidth=0.6, alpha=0.6)
    ax3d.set_box_aspect((1, 1, 1), zoom=1.4)
    ax3d.set_axis_off()
    ax3d.legend(loc="upper left", fontsize=8)

    ax2d = fig.add_subplot(1, 2, 2)
    for points, style in ((refs, dict(c="0.35", s=14)), (gts, dict(c="tab:green", s=18)),
                          (preds, dict(c="tab:red", s=18, marker="x"))):
        ax2d.scatter(*azimuth_elevation(points, up_axis), **style)
    (ga, ge), (pa, pe) = azimuth_elevation(gts, up_axis), azimuth_elevation(preds, up_axis)
    for x0, y0, x1, y1 in zip(ga, ge, pa, pe):
        if abs(x1 - x0) < 180:  # a line across the azimuth seam would span the whole map
            ax2d.plot([x0, x1], [y0, y1], color="tab:red", linewidth=0.6, alpha=0.6)
    ax2d.set_xlim(-180, 180)
    ax2d.set_ylim(-90, 90)
    ax2d.set_xlabel("azimuth (deg)")
    ax2d.set_ylabel("elevation (deg)")
    ax2d.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
