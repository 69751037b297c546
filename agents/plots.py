"""Plots shared by evaluation and training (matplotlib, Agg backend, PNG/GIF files).

* `plot_litter_panels`: litter found vs steps, mean and min-max band, one
  panel per agent (Figures 12, 14, 19).
* `plot_litter_overlay`: the same curves of several agents in one axes.
* `plot_trajectory_snapshots`: ground truth, then the belief over height
  contours with the path so far at several steps (Figure 20).
* `plot_voxels`: 3D view of the ground truth with litter beside the belief (Figure 1).
* `animate_episode`: a GIF of the belief and path over one episode.
* `plot_training_curve`: a training run's episode metric, loss and validation results.

Colours follow the paper: litter is grey in the ground truth; beliefs run
from yellow (b = 0, no litter) to blue (b = 1, litter).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402

BELIEF_CMAP = LinearSegmentedColormap.from_list("belief", ["#f5d300", "#7fbf7f", "#1f4fb4"])  # yellow -> blue
LITTER_COLOUR = "0.55"
SEAFLOOR_COLOUR = "#c8a878"


def probability(logodds: np.ndarray) -> np.ndarray:
    """Belief b = sigmoid(log-odds), computed stably in float64."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(logodds, np.float64)))


def plot_band(ax, values: np.ndarray, label: str | None = None, colour: str | None = None, ls: str = "-") -> None:
    """Mean line and min-max band of `values` (E, T + 1) against the step 0..T."""
    values = np.asarray(values, np.float64)
    steps = np.arange(values.shape[1])
    line = ax.plot(steps, values.mean(axis=0), label=label, color=colour, lw=1.6, ls=ls)[0]
    ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.2, lw=0)


def _litter_axes(ax, total: int | None, steps: int) -> None:
    ax.set_xlabel("step")
    ax.set_ylabel("litter found")
    ax.set_xlim(0, steps)
    if total is not None:
        ax.set_ylim(0, total * 1.05)
        ax.axhline(total, color="0.6", lw=0.8, ls=":")
    ax.grid(alpha=0.3)


def plot_litter_panels(curves: Mapping[str, np.ndarray], path: str | Path, total: int | None = 63) -> Path:
    """One panel per agent: mean litter found per step and the min-max band over episodes.

    curves: agent name -> (E, T + 1) litter found after t steps.
    """
    n = len(curves)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.6), squeeze=False, sharey=True)
    for ax, (name, values) in zip(axes[0], curves.items()):
        plot_band(ax, values, label="mean (band: min-max)")
        final = np.asarray(values)[:, -1]
        ax.set_title(f"{name}: {final.mean():.1f} at step {values.shape[1] - 1}")
        _litter_axes(ax, total, values.shape[1] - 1)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_litter_overlay(curves: Mapping[str, np.ndarray], path: str | Path, total: int | None = 63) -> Path:
    """Several agents' mean litter found and min-max bands in one axes."""
    many = len(curves) > 8  # then the legend goes beside the axes, where it hides no curve
    fig, ax = plt.subplots(figsize=(10.4, 5.2) if many else (6.4, 4.2))
    for i, (name, values) in enumerate(curves.items()):  # the colour cycle has 10 colours: then a new line style
        plot_band(ax, values, label=name, ls=("-", "--", ":")[i // 10 % 3])
    _litter_axes(ax, total, max(v.shape[1] for v in curves.values()) - 1)
    if many:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    else:
        ax.legend(loc="lower right", fontsize=8)  # the curves rise from the lower left: keep their start in view
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def training_minutes(metrics: Sequence[Mapping], env_steps: np.ndarray) -> np.ndarray:
    """Training wall-clock (minutes, validation excluded) of the chunks up to each of `env_steps`.

    metrics: metrics.jsonl records in order, each with env_steps (after its chunk) and chunk_seconds.
    """
    done = np.array([m["env_steps"] for m in metrics])
    seconds = np.concatenate([[0.0], np.cumsum([m["chunk_seconds"] for m in metrics])])
    return seconds[np.searchsorted(done, np.asarray(env_steps), side="right")] / 60.0


def plot_training_curve(metrics: Sequence[Mapping], evals: Sequence[Mapping], path: str | Path,
                        episode_metric: str = "litter_found") -> Path:
    """Panels: a training-episode metric and the loss against env steps (if `metrics`), validation litter
    found against env steps (if `evals`) and against training wall-clock (if the metrics time their chunks);
    no empty panel for missing data.

    metrics: the run's metrics.jsonl records (null values allowed); evals: its eval.jsonl records
    (after_50, end and, in newer runs, at_350).
    """
    timed = bool(metrics) and all("chunk_seconds" in m for m in metrics)
    n_panels = max(1, (2 if metrics else 0) + (1 + timed if evals else 0))
    fig, axes = plt.subplots(1, n_panels, figsize=(5 * n_panels, 4), squeeze=False)
    axes = list(axes[0])
    if metrics:
        steps = np.array([m["env_steps"] for m in metrics])
        values = np.array([m[episode_metric] for m in metrics], dtype=float)  # null -> NaN
        ok = np.isfinite(values)
        axes[0].plot(steps[ok], values[ok], ".", ms=3, alpha=0.5, label="per chunk")
        if ok.sum() >= 5:
            k = max(1, ok.sum() // 20)
            smooth = np.convolve(values[ok], np.ones(k) / k, mode="valid")
            axes[0].plot(steps[ok][k - 1:], smooth, "-", label=f"mean of {k}")
        axes[0].set_title(f"training episodes: {episode_metric.replace('_', ' ')} at episode end")
        axes[0].set_xlabel("env steps")
        axes[0].legend()
        axes[1].plot(steps, np.array([m["loss"] for m in metrics], dtype=float), "-", lw=1)
        axes[1].set_title("loss")
        axes[1].set_yscale("log")
        axes[1].set_xlabel("env steps")
    if evals:
        x_steps = np.array([e["env_steps"] for e in evals], dtype=float)  # floats: scientific tick labels
        xs = [(x_steps, "env steps")]
        if timed:
            xs.append((training_minutes(metrics, x_steps), "training minutes"))
        rows = [("end", "o-", "at end"), ("at_350", "^-", "at step 350"), ("after_50", "s-", "after 50 steps")]
        for ax, (x, label) in zip(axes[len(axes) - len(xs):], xs):
            for key, fmt, name in rows:
                have = [i for i, e in enumerate(evals) if key in e]
                if have:
                    ax.errorbar(x[have], [evals[i][key]["mean"] for i in have],
                                yerr=[evals[i][key]["std"] for i in have], fmt=fmt, label=name)
            ax.set_title("validation maps: litter found (greedy + breaker)")
            ax.set_xlabel(label)
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def _ground_truth(ax, heights: np.ndarray, litter: np.ndarray) -> None:
    """Heights as an image (x to the right, y up) with contours; litter cells as grey squares."""
    ax.imshow(heights.T, origin="lower", cmap="terrain", interpolation="nearest")
    ax.contour(heights.T, levels=np.unique(heights)[:-1] + 0.5, colors="k", linewidths=0.4, alpha=0.5)
    xs, ys = np.nonzero(litter)
    ax.scatter(xs, ys, marker="s", s=12, color=LITTER_COLOUR, edgecolors="k", linewidths=0.3)


def _belief_panel(ax, heights, belief_logodds, positions, step) -> object:
    image = ax.imshow(probability(belief_logodds).T, origin="lower", cmap=BELIEF_CMAP, vmin=0, vmax=1,
                      interpolation="nearest")
    ax.contour(heights.T, levels=np.unique(heights)[:-1] + 0.5, colors="k", linewidths=0.4, alpha=0.45)
    path = positions[: step + 1]
    ax.plot(path[:, 0], path[:, 1], color="crimson", lw=1.0)
    ax.plot(path[-1, 0], path[-1, 1], "o", color="crimson", ms=4)
    ax.plot(path[0, 0], path[0, 1], "s", color="crimson", ms=3)
    return image


def plot_trajectory_snapshots(
    heights: np.ndarray,
    litter: np.ndarray,
    beliefs: np.ndarray,
    steps: Sequence[int],
    positions: np.ndarray,
    path: str | Path,
    title: str | None = None,
) -> Path:
    """Figure 20: (a) ground truth, then the belief and the path after each of `steps`.

    Args:
      heights: (X, Y) int heights; litter: (X, Y) bool.
      beliefs: (S, X, Y) belief log-odds after steps[s] steps.
      steps: (S,) step counts; positions: (T + 1, 3) agent voxels after t steps.
    Plots show x to the right and y up.
    """
    heights, litter, positions = np.asarray(heights), np.asarray(litter), np.asarray(positions)
    n = len(steps) + 1
    cols = min(n, 5)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 3.0 * rows + 0.4), squeeze=False)
    axes = axes.ravel()
    _ground_truth(axes[0], heights, litter)
    axes[0].set_title("(a) ground truth", fontsize=9)
    image = None
    for i, (step, belief) in enumerate(zip(steps, beliefs), start=1):
        image = _belief_panel(axes[i], heights, belief, positions, int(step))
        axes[i].set_title(f"({chr(ord('a') + i)}) step {int(step)}", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[n:]:
        ax.axis("off")
    if image is not None:
        fig.colorbar(image, ax=axes.tolist(), shrink=0.6, label="belief b")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_oscillation(heights: np.ndarray, litter: np.ndarray, paths: Mapping[str, np.ndarray], first: int,
                     last: int, path: str | Path, title: str | None = None) -> Path:
    """Figure 13: one panel per policy (e.g. without and with the breaker) of the same episode.

    paths: name -> (T + 1, 3) positions after t steps; steps first..last are
    drawn in colour (earlier ones grey), with the cells visited at least
    three times in that span ringed and counted.
    """
    fig, axes = plt.subplots(1, len(paths), figsize=(3.6 * len(paths), 3.8), squeeze=False)
    for ax, (name, positions) in zip(axes[0], paths.items()):
        positions = np.asarray(positions)
        _ground_truth(ax, np.asarray(heights), np.asarray(litter))
        ax.plot(positions[: first + 1, 0], positions[: first + 1, 1], color="0.55", lw=0.8)
        span = positions[first: last + 1]
        ax.plot(span[:, 0], span[:, 1], color="crimson", lw=1.2)
        ax.plot(span[-1, 0], span[-1, 1], "o", color="crimson", ms=4)
        cells, counts = np.unique(span[:, :2], axis=0, return_counts=True)
        hot = cells[counts >= 3]
        ax.scatter(hot[:, 0], hot[:, 1], s=60, facecolors="none", edgecolors="navy", linewidths=1.0)
        ax.set_title(f"{name}\nsteps {first}-{last}: {len(hot)} cells visited 3+ times", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def _stepped_surface(heights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of a blocky surface: every cell a flat square top, walls between cells.

    Returns X, Y, Z of shape (2 X, 2 Y); face (a, b) is the top of cell
    (a // 2, b // 2) when a and b are both even, otherwise a wall.
    """
    size_x, size_y = heights.shape
    xs = (np.arange(2 * size_x) // 2) + np.tile([-0.5, 0.5], size_x)
    ys = (np.arange(2 * size_y) // 2) + np.tile([-0.5, 0.5], size_y)
    grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
    z = heights[np.arange(2 * size_x)[:, None] // 2, np.arange(2 * size_y)[None, :] // 2].astype(float)
    return grid_x, grid_y, z


def plot_voxels(
    heights: np.ndarray,
    litter: np.ndarray,
    belief_logodds: np.ndarray,
    path: str | Path,
    title: str | None = None,
) -> Path:
    """Figure 1 in 3D: the voxel surface of the seafloor, ground truth (litter grey) beside the belief.

    Each cell is drawn as a flat voxel top with walls to its neighbours (one
    stepped surface, much faster than `Axes3D.voxels` at 32 x 32 x 24). Belief
    colours run from yellow (b = 0) to blue (b = 1); unmeasured cells (b = 0.5)
    show the middle of the map.
    """
    heights = np.asarray(heights)
    grid_x, grid_y, z = _stepped_surface(heights)
    cell = (np.arange(2 * heights.shape[0] - 1)[:, None] // 2, np.arange(2 * heights.shape[1] - 1)[None, :] // 2)
    is_top = (np.arange(2 * heights.shape[0] - 1)[:, None] % 2 == 0) & (np.arange(2 * heights.shape[1] - 1)[None, :] % 2 == 0)
    wall = np.array(matplotlib.colors.to_rgba(SEAFLOOR_COLOUR))
    truth_top = np.where(np.asarray(litter)[..., None], matplotlib.colors.to_rgba(LITTER_COLOUR), wall)
    belief_top = BELIEF_CMAP(probability(belief_logodds))

    fig = plt.figure(figsize=(10, 4.6))
    for i, (top, label) in enumerate(((truth_top, "ground truth (litter grey)"), (belief_top, "belief (yellow 0, blue 1)"))):
        colours = np.where(is_top[..., None], top[cell], wall * np.array([0.8, 0.8, 0.8, 1.0]))
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.plot_surface(grid_x, grid_y, z, facecolors=colours, rstride=1, cstride=1, linewidth=0,
                        antialiased=False, shade=False)
        ax.set_box_aspect((heights.shape[0], heights.shape[1], max(np.ptp(heights), 1) * 1.5))
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("height")
        ax.view_init(elev=50, azim=-60)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def animate_episode(
    heights: np.ndarray,
    litter: np.ndarray,
    beliefs: np.ndarray,
    positions: np.ndarray,
    path: str | Path,
    title: str | None = None,
    every: int = 4,
    fps: int = 12,
) -> Path:
    """GIF of one episode: ground truth beside the belief and path, every `every` steps.

    beliefs: (T + 1, X, Y) log-odds; positions: (T + 1, 3).
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    heights, positions = np.asarray(heights), np.asarray(positions)
    frames = list(range(0, beliefs.shape[0], every))
    if frames[-1] != beliefs.shape[0] - 1:
        frames.append(beliefs.shape[0] - 1)
    fig, (ax_truth, ax_belief) = plt.subplots(1, 2, figsize=(7.0, 3.6))
    _ground_truth(ax_truth, heights, litter)
    ax_truth.set_title("ground truth", fontsize=9)
    image = ax_belief.imshow(probability(beliefs[0]).T, origin="lower", cmap=BELIEF_CMAP, vmin=0, vmax=1,
                             interpolation="nearest")
    ax_belief.contour(heights.T, levels=np.unique(heights)[:-1] + 0.5, colors="k", linewidths=0.4, alpha=0.45)
    (trail,) = ax_belief.plot([], [], color="crimson", lw=1.0)
    (agent,) = ax_belief.plot([], [], "o", color="crimson", ms=4)
    for ax in (ax_truth, ax_belief):
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=10)

    def draw(t):
        image.set_data(probability(beliefs[t]).T)
        trail.set_data(positions[: t + 1, 0], positions[: t + 1, 1])
        agent.set_data(positions[t : t + 1, 0], positions[t : t + 1, 1])
        ax_belief.set_title(f"belief, step {t}", fontsize=9)
        return image, trail, agent

    animation = FuncAnimation(fig, draw, frames=frames, blit=False)
    animation.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return Path(path)
