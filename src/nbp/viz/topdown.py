"""Top-down pictures of scenes and episodes (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402


#: Floor-plan colours (RGB in [0, 1]) and what they mean, shared by every top-down picture. The second
#: is the reachable floor that the lattice of the agent's moves through the start misses (drawn only
#: where the picture knows that lattice: :func:`_floor_plan`).
FLOOR_COLOURS = (((0.85, 0.90, 0.97), "reachable floor"), ((0.99, 0.93, 0.82), "reachable, off the move lattice"),
                 ((0.93, 0.93, 0.93), "free, not reachable"), ((0.25, 0.25, 0.25), "obstacle at body height"))

#: Resolution of the PNG pictures; coverage plots are also written as PDF (vector) for papers.
DPI = 150


def _floor_plan(ax, scene, lattice_floor: np.ndarray | None = None) -> list:
    """Draw the scene's free-space grid; return legend handles for its colours. ``lattice_floor``
    ``(nz, nx)`` bool on the free-space grid: the reachable floor the move lattice reaches
    (:class:`nbp.scenes.navigation.LatticeReach`); the rest of the reachable floor is drawn apart."""
    from matplotlib.patches import Patch

    free = scene.free
    img = np.full(free.reachable.shape + (3,), 1.0)
    (reach, _), (missed, _), (unreached, _), (obstacle, _) = FLOOR_COLOURS
    img[free.geometry_free & ~free.reachable] = unreached
    img[free.reachable] = reach
    off_lattice = None if lattice_floor is None else free.reachable & ~lattice_floor
    if off_lattice is not None:
        img[off_lattice] = missed
    img[free.obstacles] = obstacle
    ax.imshow(img, origin="upper", extent=(*free.frame.extent()[:2], free.frame.extent()[3], free.frame.extent()[2]),
              interpolation="nearest")
    shown = [entry for i, entry in enumerate(FLOOR_COLOURS) if i != 1 or off_lattice is not None and off_lattice.any()]
    return [Patch(facecolor=c, edgecolor="0.6", label=label) for c, label in shown]


def legend_below(ax, handles: list, ncol: int = 3) -> None:
    """A legend under the axes, where it hides nothing of the map."""
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=ncol, fontsize=8,
              frameon=False)


def draw_episode(ax, scene, trajectory: list, covered: np.ndarray | None, n_headings: int = 8,
                 max_points: int = 60000, move_step: float | None = None, last_move: int | None = None):
    """Draw one episode into ``ax``: floor plan, trajectory coloured by move, and the ground-truth
    surface near the agent's height (from 1.2 m below to 0.6 m above the camera: the walls it sees;
    the floor and ceiling would hide them) as covered (green) / missed (red). ``trajectory``:
    ``[[x, z, heading], ...]``; ``covered``: ``(N,)`` bool over ``scene.gt_points``. The reachable
    floor that the lattice of ``move_step`` metres through the first pose misses has its own tint;
    without ``move_step``, that of the lattice the scene last computed through it
    (:meth:`nbp.scenes.scene.Scene.known_lattice_reach`: the episode's, whose start the environment
    checked), none if there is none. ``last_move``: the move the colour scale ends at (the longest of
    several panels; default this episode's last). Returns ``(legend handles, the trajectory's line
    collection for a colour bar, or None)``."""
    reach = None
    if len(trajectory):
        start = np.asarray(trajectory[0][:2], dtype=np.float64)
        reach = scene.known_lattice_reach(start) if move_step is None else scene.lattice_reach(start, move_step)
    handles = _floor_plan(ax, scene, None if reach is None else reach.floor)
    if covered is not None:
        pts = scene.gt_points
        y = scene.camera_y
        band = (pts[:, 1] > y - 1.2) & (pts[:, 1] < y + 0.6)
        idx = np.flatnonzero(band)
        if len(idx) > max_points:
            idx = np.random.default_rng(0).choice(idx, max_points, replace=False)
        for mask, color in ((~covered[idx], "#d62728"), (covered[idx], "#2ca02c")):
            sel = idx[mask]
            ax.scatter(pts[sel, 0], pts[sel, 2], s=0.3, c=color, linewidths=0, rasterized=True)
        handles += [Line2D([], [], marker="o", ls="", color=c, label=lab) for c, lab in
                    (("#2ca02c", "surface covered"), ("#d62728", "surface missed"))]
    traj = np.asarray(trajectory, dtype=np.float64)
    lc = None
    if len(traj) > 1:
        segs = np.stack([traj[:-1, :2], traj[1:, :2]], axis=1)
        lc = LineCollection(segs, cmap="plasma", linewidths=2.0)
        lc.set_array(np.arange(1, len(segs) + 1))  # segment k is move k
        if last_move:  # one scale over several panels
            lc.set_clim(1, max(last_move, 2))
        ax.add_collection(lc)
    if len(traj):
        ax.plot(traj[0, 0], traj[0, 1], "o", color="navy", ms=8)
        yaw = 2 * np.pi * traj[:, 2] / n_headings
        # angles="xy": the arrows follow the data axes, whose z runs downwards ("uv" would draw +z upwards)
        ax.quiver(traj[:, 0], traj[:, 1], np.cos(yaw), np.sin(yaw), angles="xy", color="k", scale=40, width=0.002,
                  alpha=0.6)
        handles += [Line2D([], [], marker="o", ls="", color="navy", label="start"),
                    Line2D([], [], marker=r"$\rightarrow$", ls="", color="k", ms=10, label="heading")]
    ax.set_xlabel("x (m)")
    ax.set_aspect("equal")
    return handles, lc


def episode_picture(scene, trajectory: list, covered: np.ndarray | None, path: str | Path, title: str = "",
                    n_headings: int = 8, max_points: int = 60000, move_step: float | None = None) -> None:
    """One episode's top-down picture (:func:`draw_episode`), with a colour bar of the moves and
    the legend below, written to ``path``."""
    fig, ax = plt.subplots(figsize=(8, 8 * scene.free.reachable.shape[0] / max(scene.free.reachable.shape[1], 1) + 1.2))
    handles, lc = draw_episode(ax, scene, trajectory, covered, n_headings, max_points, move_step)
    if lc is not None:
        fig.colorbar(lc, ax=ax, fraction=0.035, label="move")
    ax.set_ylabel("z (m)")
    ax.set_title(title)
    legend_below(ax, handles)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


#: The file types :func:`episodes_side_by_side` writes, by the path's suffix.
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def episodes_side_by_side(scene, panels: list[tuple[list, np.ndarray | None, str]], path: str | Path,
                          title: str = "", n_headings: int = 8, max_points: int = 60000,
                          move_step: float | None = None, note: str = "") -> None:
    """Episodes of one scene in panels side by side on the same axes (the paper's Figure 4): each
    panel ``(trajectory, covered, title)`` drawn by :func:`draw_episode`, one colour scale of the
    moves (to the longest episode), one legend below, ``note`` in small print under it. Written to
    ``path``; its suffix (``.png``, ``.pdf``, ``.svg``) decides the file type."""
    suffix = Path(path).suffix.lower()
    if suffix not in FIGURE_SUFFIXES:
        raise ValueError(f"{path}: a figure is written as {', '.join(FIGURE_SUFFIXES)} (by its suffix)")
    import textwrap

    n = max(len(panels), 1)
    rows, cols = scene.free.reachable.shape
    # Sizes in inches, so that the panels (equal aspect) fill the figure: no band left empty above them.
    panel_w, gap, left, right, top, bottom = 4.8, 0.3, 0.7, 1.0, 0.85, 1.3 if note else 1.0
    panel_h = panel_w * rows / max(cols, 1)
    width, height = left + n * panel_w + (n - 1) * gap + right, top + panel_h + bottom
    fig, axes = plt.subplots(1, n, figsize=(width, height), sharex=True, sharey=True, squeeze=False)
    fig.subplots_adjust(left=left / width, right=1 - right / width, top=1 - top / height, bottom=bottom / height,
                        wspace=gap / panel_w)
    last = max((len(t) - 1 for t, _, _ in panels), default=1)
    handles, lc = [], None
    for ax, (trajectory, covered, panel_title) in zip(axes[0], panels):
        h, line = draw_episode(ax, scene, trajectory, covered, n_headings, max_points, move_step, last_move=last)
        ax.set_title(panel_title, fontsize=10)
        handles = h if len(h) > len(handles) else handles
        lc = lc or line
    axes[0][0].set_ylabel("z (m)")
    if lc is not None:  # one scale for every panel, as tall as they are
        fig.colorbar(lc, cax=axes[0][-1].inset_axes([1.04, 0.0, 0.04, 1.0]), label="move")
    if title:
        fig.suptitle(title, fontsize=11, y=1 - 0.12 / height, va="top")
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 4), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, (bottom - 0.45) / height))
    if note:
        fig.text(0.5, 0.05 / height, "\n".join(textwrap.wrap(note, int(width * 15))), ha="center", va="bottom",
                 fontsize=7)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def coverage_plot(curves: dict[str, list[np.ndarray]], path: str | Path, title: str = "") -> None:
    """Mean coverage over steps, one curve per policy, with a band of +-1 sample standard deviation
    over its episodes (none for a single episode). Written to ``path`` (PNG) and beside it as PDF."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, cs in curves.items():
        arr = np.asarray(cs, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[None]
        m = arr.mean(axis=0)
        t = np.arange(arr.shape[1])
        (line,) = ax.plot(t, m, label=f"{name} (n={arr.shape[0]})")
        if arr.shape[0] > 1:
            s = arr.std(axis=0, ddof=1)
            ax.fill_between(t, m - s, m + s, alpha=0.2, color=line.get_color(), linewidth=0)
    ax.set_xlabel("step")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("surface coverage")
    ax.set_ylim(0, 1)
    ax.set_xlim(0, max((len(np.atleast_2d(c)[0]) for c in curves.values()), default=1) - 1)
    ax.grid(alpha=0.3)
    ax.legend(title="mean ± 1 std over episodes", fontsize=8, title_fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    fig.savefig(Path(path).with_suffix(".pdf"))
    plt.close(fig)
