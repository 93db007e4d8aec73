"""Top-down pictures of scenes and episodes (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402


def _floor_plan(ax, scene) -> None:
    free = scene.free
    img = np.full(free.reachable.shape + (3,), 1.0)
    img[free.geometry_free & ~free.reachable] = (0.93, 0.93, 0.93)
    img[free.reachable] = (0.85, 0.90, 0.97)
    img[free.obstacles] = (0.25, 0.25, 0.25)
    ax.imshow(img, origin="upper", extent=(*free.frame.extent()[:2], free.frame.extent()[3], free.frame.extent()[2]),
              interpolation="nearest")


def episode_picture(scene, trajectory: list, covered: np.ndarray | None, path: str | Path, title: str = "",
                    n_headings: int = 8, max_points: int = 60000) -> None:
    """Floor plan, trajectory coloured by time, and the ground-truth surface near the agent's
    height as covered (green) / missed (red). ``trajectory``: ``[[x, z, heading], ...]``;
    ``covered``: ``(N,)`` bool over ``scene.gt_points``."""
    fig, ax = plt.subplots(figsize=(8, 8 * scene.free.reachable.shape[0] / max(scene.free.reachable.shape[1], 1) + 0.8))
    _floor_plan(ax, scene)
    if covered is not None:
        pts = scene.gt_points
        y = scene.camera_y
        band = (pts[:, 1] > y - 1.2) & (pts[:, 1] < y + 0.6)
        idx = np.flatnonzero(band)
        if len(idx) > max_points:
            idx = np.random.default_rng(0).choice(idx, max_points, replace=False)
        for mask, color, label in ((~covered[idx], "#d62728", "missed"), (covered[idx], "#2ca02c", "covered")):
            sel = idx[mask]
            ax.scatter(pts[sel, 0], pts[sel, 2], s=0.3, c=color, linewidths=0, label=label, rasterized=True)
    traj = np.asarray(trajectory, dtype=np.float64)
    if len(traj) > 1:
        segs = np.stack([traj[:-1, :2], traj[1:, :2]], axis=1)
        lc = LineCollection(segs, cmap="plasma", linewidths=2.0)
        lc.set_array(np.arange(len(segs)))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, fraction=0.035, label="step")
    if len(traj):
        ax.plot(traj[0, 0], traj[0, 1], "o", color="navy", ms=8)
        yaw = 2 * np.pi * traj[:, 2] / n_headings
        # angles="xy": the arrows follow the data axes, whose z runs downwards ("uv" would draw +z upwards)
        ax.quiver(traj[:, 0], traj[:, 1], np.cos(yaw), np.sin(yaw), angles="xy", color="k", scale=40, width=0.002,
                  alpha=0.6)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal")
    ax.set_title(title)
    handles = [Line2D([], [], marker="o", ls="", color=c, label=lab) for c, lab in
               (("#2ca02c", "covered"), ("#d62728", "missed"), ("navy", "start"))]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def coverage_plot(curves: dict[str, list[np.ndarray]], path: str | Path, title: str = "") -> None:
    """Mean coverage over steps with a +-1 std band, one curve per policy."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, cs in curves.items():
        arr = np.asarray(cs, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[None]
        m, s = arr.mean(axis=0), arr.std(axis=0)
        t = np.arange(arr.shape[1])
        ax.plot(t, m, label=f"{name} (n={arr.shape[0]})")
        ax.fill_between(t, m - s, m + s, alpha=0.2)
    ax.set_xlabel("step")
    ax.set_ylabel("surface coverage")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
