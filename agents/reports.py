"""Reports of an evaluation: the Table-1 text, per-step curves (CSV), plots and metrics.json.

    write_report([results_a, results_b], out, config={...})    # what `python -m experiments.evaluate` writes
    print(table([results_a, results_b]))
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.evaluation import EARLY_STEP, Results


def table(results: Sequence[Results]) -> str:
    """Table 1 as text: litter found after 50 steps and at the end (mean, std, min, max, % of total)."""
    width = max([24, *(len(r.name) for r in results)])  # the agents' column
    header = (
        f"{'agent':<{width}} | {'after 50 steps':^34} | {'at the end':^40} | {'FP':>4}\n"
        f"{'':<{width}} | {'mean':>6} {'std':>6} {'min':>4} {'max':>4} {'%':>5}     "
        f"| {'step':>5} {'mean':>6} {'std':>6} {'min':>4} {'max':>4} {'%':>5}     | {'end':>4}"
    )
    lines = [header, "-" * len(header.splitlines()[1])]
    for r in results:
        a, e = r.row(EARLY_STEP), r.row(r.steps)
        lines.append(
            f"{r.name:<{width}} | {a['mean']:6.1f} {a['std']:6.1f} {a['min']:4d} {a['max']:4d} {a['percent']:4.0f}%     "
            f"| {e['step']:5d} {e['mean']:6.1f} {e['std']:6.1f} {e['min']:4d} {e['max']:4d} {e['percent']:4.0f}%     "
            f"| {e['false_positives']:4.2f}"
        )
    return "\n".join(lines)


def safe_name(name: str) -> str:
    """A file-name-safe version of an agent label."""
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", name).strip("_") or "agent"


def write_curves_csv(results: Results, path: Path) -> None:
    """One row per step: mean/std/min/max of litter found, mean FP, entropy, discovered, then every episode."""
    found = results.litter_found
    columns = ["step", "litter_mean", "litter_std", "litter_min", "litter_max",
               "false_positives_mean", "entropy_mean", "discovered_mean"]
    columns += [f"litter_ep{i}" for i in range(results.episodes)]
    rows = [",".join(columns)]
    for t in range(results.steps + 1):
        stats = [t, found[:, t].mean(), found[:, t].std(), found[:, t].min(), found[:, t].max(),
                 results.false_positives[:, t].mean(), results.entropy[:, t].mean(), results.discovered[:, t].mean()]
        cells = [str(t)] + [f"{v:.4f}" for v in stats[1:]] + [str(int(v)) for v in found[:, t]]
        rows.append(",".join(cells))
    path.write_text("\n".join(rows) + "\n")


def read_curves_csv(path: Path) -> np.ndarray:
    """The litter found per episode and step, (episodes, T + 1) int, of a `write_curves_csv` file."""
    lines = path.read_text().splitlines()
    first = lines[0].split(",").index("litter_ep0")
    return np.array([[int(v) for v in line.split(",")[first:]] for line in lines[1:]]).T


def write_report(
    results: Sequence[Results],
    out: Path,
    config: dict[str, Any],
    episode: int = 0,
    gif: dict[str, tuple] | None = None,
) -> dict[str, Any]:
    """metrics.json, curves_<agent>.csv and the PNGs (and GIFs) of an evaluation in `out`."""
    from agents import plots

    out.mkdir(parents=True, exist_ok=True)
    metrics = {"config": config, "agents": {}}
    for r in results:
        stem = safe_name(r.name)
        write_curves_csv(r, out / f"curves_{stem}.csv")
        ep = min(episode, r.episodes - 1)
        plots.plot_trajectory_snapshots(
            r.heights[ep], r.litter[ep], r.beliefs[ep], r.snapshot_steps, r.positions[ep],
            out / f"trajectory_{stem}.png", title=f"{r.name}, episode {ep} (map {int(r.map_ids[ep])})",
        )
        plots.plot_voxels(
            r.heights[ep], r.litter[ep], r.beliefs[ep, -1], out / f"voxels_{stem}.png",
            title=f"{r.name}, episode {ep}, after {int(r.snapshot_steps[-1])} steps",
        )
        metrics["agents"][r.name] = {
            **r.summary(),
            "litter_found_end": r.litter_found[:, -1].tolist(),
            "litter_found_after_50": r.litter_found[:, min(EARLY_STEP, r.steps)].tolist(),
            "map_ids": r.map_ids.tolist(),
            "map_source_ids": r.map_source_ids.tolist(),
            "curve_mean": r.litter_found.mean(axis=0).round(3).tolist(),
        }
    for name, (heights, litter, beliefs, positions) in (gif or {}).items():
        plots.animate_episode(heights, litter, beliefs, positions, out / f"episode_{safe_name(name)}.gif", title=name)
    curves = {r.name: r.litter_found for r in results}
    plots.plot_litter_panels(curves, out / "litter_vs_steps.png", total=results[0].total_litter)
    if len(results) > 1:
        plots.plot_litter_overlay(curves, out / "litter_vs_steps_compare.png", total=results[0].total_litter)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "table.txt").write_text(table(results) + "\n")
    return metrics


# ---- a learner's curve against a baseline's -------------------------------------------------------------
def _spans(steps: np.ndarray) -> str:
    """'25–48, 52–142' for the sorted steps [25, 26, ..., 48, 52, ...]."""
    breaks = np.flatnonzero(np.diff(steps) > 1)
    starts, ends = steps[np.r_[0, breaks + 1]], steps[np.r_[breaks, len(steps) - 1]]
    return ", ".join(f"{a}" if a == b else f"{a}–{b}" for a, b in zip(starts, ends))


def comparison(curve, baseline, first: int = 25, map_gaps=None) -> str:
    """Where the mean curve `curve` (T + 1,) is behind `baseline` (T + 1,) at the steps first..T.

    'ahead at every step 25–400 (by ≥ 1.2)' or 'behind at 25–48, 52–142 (by ≤ 1.4, at step 34)'; a tie counts
    as behind. With `map_gaps` (maps, T + 1), the learner's minus the baseline's litter on each map (the same
    maps, litter and noise), the steps where the mean gap is more than two standard errors of it below zero
    follow: '...; over 2 s.e. at 30–33' or '...; over 2 s.e. nowhere'."""
    steps = np.arange(first, len(curve))
    gap = np.asarray(curve, np.float64)[first:] - np.asarray(baseline, np.float64)[first:]
    if np.all(gap > 0):
        return f"ahead at every step {first}–{steps[-1]} (by ≥ {gap.min():.1f})"
    worst = int(np.argmin(gap))
    text = f"behind at {_spans(steps[gap <= 0])} (by ≤ {abs(gap[worst]):.1f}, at step {steps[worst]}"
    if map_gaps is None:
        return text + ")"
    map_gaps = np.asarray(map_gaps, np.float64)[:, first:]
    se = map_gaps.std(axis=0, ddof=1) / np.sqrt(len(map_gaps))
    clear = steps[map_gaps.mean(axis=0) + 2 * se < 0]
    return text + f"; over 2 s.e. {'at ' + _spans(clear) if len(clear) else 'nowhere'})"


def baseline_table(curves: dict[str, np.ndarray], baselines: list[str], per_map: dict | None = None,
                   first: int = 25) -> str:
    """Each learner's mean curve against each baseline's (`baselines`, names in `curves`) at every step from
    `first` (`comparison`); where both have `per_map` curves (runs, maps, T + 1), with the steps where the
    learner's seed-mean is behind by more than two standard errors of the per-map gap. The last column counts
    the steps where the learner is behind (or level with) at least one of the baselines."""
    learners = [name for name in curves if name not in baselines]
    present, per_map = [name for name in baselines if name in curves], per_map or {}
    if not learners or not present:
        return ""
    best = np.max([curves[b][0] for b in present], axis=0)[first:]
    lines = ["| mean curve | " + " | ".join(present) + " | steps behind any |", "|" + "---|" * (len(present) + 2)]
    for name in learners:
        mean = curves[name].mean(axis=0)
        gaps = {b: per_map[name].mean(axis=0) - per_map[b][0] for b in present
                if name in per_map and b in per_map and per_map[name].shape[1:] == per_map[b].shape[1:]}
        behind = int(np.sum(mean[first:] <= best))
        lines.append(f"| {name} | " + " | ".join(comparison(mean, curves[b][0], first, gaps.get(b)) for b in present)
                     + f" | {behind} of {len(best)} |")
    return (f"Against the baselines, every step from {first} to {len(best) + first - 1} (s.e.: the standard error of"
            " the mean over maps of the learner's seed-mean minus the baseline's litter found on each map):\n\n"
            + "\n".join(lines) + "\n\n")
