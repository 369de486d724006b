"""Viewing-sphere figures: where the references, the ground truth and the predictions look from.

A rotation R (object to OpenCV camera) with the object in front of the camera puts the camera,
in object coordinates, on the ray ``-R^T e_z = -R[2, :]``; that unit vector is the viewpoint
plotted here (in-plane roll does not move it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from effgrot_jax import conventions, rotations


def _save(fig, path, dpi: int) -> Path:
    """Writes ``fig`` as a PNG at ``path`` (folders made as needed), closes it, returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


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
    for points, style in (
        (refs, dict(c="0.35", s=14)),
        (gts, dict(c="tab:green", s=18)),
        (preds, dict(c="tab:red", s=18, marker="x")),
    ):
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
    return _save(fig, path, dpi=110)


AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")  # object x, y, z


def draw_object_axes(ax, R, size: int, linestyle: str = "-", linewidth: float = 2.5) -> None:
    """Draws the object's axes (x red, y green, z blue) from the centre of a ``size``-pixel crop
    shown with ``imshow``: axis ``i`` points along ``R[:2, i]`` on screen (OpenCV camera: x right,
    y down; orthographic, which a small crop is close to). Axes pointing at the camera are
    drawn shorter, as they look."""
    centre, length = (size - 1) / 2.0, 0.42 * size
    for i, colour in enumerate(AXIS_COLOURS):
        dx, dy = np.asarray(R, np.float64)[:2, i] * length
        ax.plot(
            [centre, centre + dx],
            [centre, centre + dy],
            color=colour,
            linestyle=linestyle,
            linewidth=linewidth,
            solid_capstyle="round",
        )


def plot_prediction_check(shown: list[dict], ref_crops: np.ndarray, path, top: int = 3) -> Path:
    """Writes a PNG a person can check at a glance: one row per query, its crop with the predicted
    axes (solid; ground truth dashed where known) and the ``top`` references it attended to most.

    ``shown``: dicts with ``crop`` (S, S, 3) uint8, ``R`` (3, 3), ``attention`` (K,), ``gt`` (3, 3) or
    None, ``name``, ``trusted``, and optionally ``seen`` (S, S, 3): what the encoder saw of the crop
    (a segmenter's output), shown beside it; ``ref_crops`` (K, S, S, 3) uint8.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not shown:
        raise ValueError("plot_prediction_check: nothing to show")
    seen = all("seen" in query for query in shown)
    columns = top + 1 + seen
    fig, axes = plt.subplots(len(shown), columns, figsize=(2.3 * columns, 2.5 * len(shown)), squeeze=False)
    for row, query in zip(axes, shown):
        size = query["crop"].shape[0]
        row[0].imshow(query["crop"])
        draw_object_axes(row[0], query["R"], size)
        title = query["name"] + ("" if query["trusted"] else "\n(low confidence)")
        if query["gt"] is not None:
            draw_object_axes(row[0], query["gt"], size, linestyle="--", linewidth=1.2)
            error = np.degrees(rotations.pairwise_angles_np(query["gt"][None], query["R"][None])[0, 0])
            title += f"\nerror {error:.1f} deg"
        row[0].set_title(title, fontsize=8)
        if seen:
            row[1].imshow(query["seen"])
            row[1].set_title("what the encoder sees", fontsize=8)
        for ax, k in zip(row[1 + seen :], np.argsort(-query["attention"])[:top]):
            ax.imshow(ref_crops[k])
            ax.set_title(f"reference {k}: attention {query['attention'][k]:.2f}", fontsize=8)
        for ax in row:
            ax.set_axis_off()
    fig.suptitle("predicted axes (x red, y green, z blue; ground truth dashed) | most attended references", fontsize=9)
    return _save(fig, path, dpi=100)


def plot_camera_convention(path) -> Path:
    """Writes the picture of the project's convention: the OpenCV camera's axes as seen in the
    image (x right, y down, z into the scene) and from the side, with an object and its axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (front, side) = plt.subplots(1, 2, figsize=(9, 4))
    arrow = dict(width=0.012, head_width=0.06, length_includes_head=True)
    # What the camera sees: the image, its axes from the principal point, the object's axes.
    front.add_patch(plt.Rectangle((-1, -0.75), 2, 1.5, fill=False, color="0.4"))
    front.arrow(0, 0, 0.6, 0, color="k", **arrow)
    front.arrow(0, 0, 0, 0.6, color="k", **arrow)  # y axis of the plot is flipped below: this points down
    front.text(0.63, -0.05, "x", fontsize=11)
    front.text(0.05, 0.68, "y", fontsize=11)
    front.plot(0, 0, marker="o", markersize=12, markerfacecolor="none", color="k")
    front.plot(0, 0, marker="x", markersize=8, color="k")
    front.text(-0.32, -0.12, "z (into\nthe image)", fontsize=8, ha="center")
    R = conventions.quaternion_to_matrix([0.9, 0.3, -0.25, 0.2])
    for i, (colour, name) in enumerate(zip(AXIS_COLOURS, "xyz")):
        tip = 0.3 * R[:2, i] + np.array([0.6, -0.5])
        front.plot([0.6, tip[0]], [-0.5, tip[1]], color=colour, linewidth=2.5)
        front.text(*(tip + 0.04), f"object {name}", color=colour, fontsize=8)
    front.set(xlim=(-1.1, 1.1), ylim=(0.85, -0.85), aspect="equal", title="the image (camera view)")
    # From the side: the camera looks along +z; y points down.
    side.plot([0, 0.35, 0.35, 0], [0, -0.2, 0.2, 0], color="0.4")
    side.arrow(0, 0, 1.0, 0, color="k", **arrow)
    side.arrow(0, 0, 0, 0.6, color="k", **arrow)
    side.text(1.02, -0.05, "z (forward)", fontsize=9)
    side.text(0.05, 0.68, "y (down)", fontsize=9)
    side.add_patch(plt.Circle((1.6, 0), 0.22, color="0.8"))
    side.text(1.6, -0.32, "object at t", ha="center", fontsize=9)
    side.set(xlim=(-0.3, 2.1), ylim=(0.85, -0.85), aspect="equal", title="from the side")
    for ax in (front, side):
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        "R is the object-to-camera rotation in OpenCV camera axes: x_cam = R @ x_obj + t (BOP cam_R_m2c)", fontsize=10
    )
    return _save(fig, path, dpi=110)
