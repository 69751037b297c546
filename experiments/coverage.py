"""Figures 7-8: the coverage gridworld, trained with collision-free training and with terminal collisions.

    python -m experiments.coverage --out runs/coverage --seeds 0 1 --jobs 2    # train (resumable), then report
    python -m experiments.coverage --out runs/coverage --seeds 0 1 --report    # the report only

Each (variant, seed) is one `experiments.train --config coverage` run in
`OUT/<variant>_s<seed>` (random 12 x 12 layouts, `mapping_jax.gridworld`):
"collision_free" is the preset as it is (an illegal move is replaced and
stored as in Figure 9), "terminal" lets a collision end the episode with
r = -1. Finished runs are skipped, interrupted ones resume bit for bit.

The report plays each run's greedy policy (the best legal move) for the
episode length, `EPISODES` starts per layout (the same starts for every
run), on the fixed layouts of `mapping_jax.gridworld.LAYOUTS`, which
training never sees, and writes `OUT/coverage.md`: the entropy left per
layout as a percentage of its free cells, mean +- std over seeds, and
`OUT/coverage.png`: the layouts (Figure 7) and the mean entropy left per
cell, one row per variant (Figure 8). The paper's point: an agent that
learned with terminal collisions stays away from the cells next to
obstacles, so the long tunnel keeps more of its entropy.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.runner import exit_if_failed, run_command, run_dir, train_all
from mapping_jax.cli import exit_with_error

VARIANTS: dict[str, tuple[str, ...]] = {"collision_free": ("collision_free=true",),
                                        "terminal": ("collision_free=false",)}
EPISODES = 20


def train_command(out: Path, variant: str, seed: int, sets: tuple[str, ...] = ()) -> list[str]:
    """The `experiments.train` command of one run (new or resumed); `sets`: extra overrides (tests: a tiny budget)."""
    return run_command(run_dir(out, variant, seed), "coverage", [f"seed={seed}", *VARIANTS[variant], *sets])


def finished(path: Path) -> bool:
    """The run reached its total env steps (the gridworld trains without validation, so no final_eval.json)."""
    metrics, config = path / "metrics.jsonl", path / "config.json"
    if not (metrics.exists() and config.exists()):
        return False
    lines = metrics.read_text().splitlines()
    total = json.loads(config.read_text())["schedule"]["total_env_steps"]
    return bool(lines) and json.loads(lines[-1])["env_steps"] >= total


def entropy_left(path: Path, layouts: np.ndarray) -> np.ndarray:
    """(L, EPISODES, H, W) entropy left by the run's greedy policy on `layouts`."""
    from agents.evaluation import coverage_entropy_left
    from agents.runs import GreedyQ, load_run

    config, network, variables = load_run(path)
    q = GreedyQ(network)
    steps = config.env.max_steps or 100
    return coverage_entropy_left(lambda obs: q(variables, obs[None])[0], layouts, steps, EPISODES)


def neighbour_entropy(obs):
    """(4,) Q-values of a non-learned reference: the entropy left in the cell each move leads to (-1 off the grid)."""
    import jax.numpy as jnp

    from mapping_jax import gridworld as gw

    height, width, _ = obs.shape
    target = gw.agent_cell(obs)[None] + jnp.asarray(gw.MOVES)
    inside = (target >= 0).all(axis=1) & (target[:, 0] < height) & (target[:, 1] < width)
    rows, columns = jnp.clip(target[:, 0], 0, height - 1), jnp.clip(target[:, 1], 0, width - 1)
    return jnp.where(inside, obs[rows, columns, 1], -1.0)


def report(out: Path, seeds: list[int]) -> str:
    """Markdown table (entropy left in % of free cells per layout, mean +- std over seeds) and the figure."""
    from mapping_jax import gridworld as gw

    names = list(gw.LAYOUTS)
    layouts = gw.layout_bank(names)
    free = (~layouts).sum(axis=(1, 2))
    maps, lines = {}, ["| variant | seeds | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for variant in VARIANTS:
        runs = [entropy_left(run_dir(out, variant, s), layouts) for s in seeds if finished(run_dir(out, variant, s))]
        if not runs:
            continue
        percent = np.array([100.0 * r.sum(axis=(2, 3)).mean(axis=1) / free for r in runs])  # (seeds, L)
        cells = [f"{m:.1f} ± {s:.1f}" for m, s in zip(percent.mean(axis=0), percent.std(axis=0))]
        lines.append(f"| {variant} | {len(runs)} | " + " | ".join(cells) + " |")
        maps[variant] = np.mean([r.mean(axis=1) for r in runs], axis=0)  # (L, H, W)
    from agents.evaluation import coverage_entropy_left

    reference = coverage_entropy_left(neighbour_entropy, layouts, gw.GridParams().max_steps, EPISODES)
    percent = 100.0 * reference.sum(axis=(2, 3)).mean(axis=1) / free
    lines.append("| (reference) neighbour-entropy greedy | – | " + " | ".join(f"{p:.1f}" for p in percent) + " |")
    text = ("Entropy left after the greedy policy's episode, % of the layout's free cells "
            f"({EPISODES} starts per layout, mean ± std over seeds):\n\n" + "\n".join(lines) + "\n")
    out.mkdir(parents=True, exist_ok=True)
    (out / "coverage.md").write_text(text)
    plot(layouts, names, maps, out / "coverage.png")
    return text


def plot(layouts: np.ndarray, names: list[str], maps: dict[str, np.ndarray], path: Path) -> Path:
    """Row 0: the layouts (obstacles white, Figure 7); one row per variant: mean entropy left per cell (Figure 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1 + len(maps), len(names), figsize=(2.2 * len(names), 2.3 * (1 + len(maps))),
                             squeeze=False)
    for j, name in enumerate(names):
        axes[0, j].imshow(layouts[j], cmap="gray", vmin=0, vmax=1)
        axes[0, j].set_title(name)
        for i, (variant, left) in enumerate(maps.items(), start=1):
            image = axes[i, j].imshow(np.where(layouts[j], np.nan, left[j]), cmap="viridis", vmin=0, vmax=1)
            if j == 0:
                axes[i, j].set_ylabel(variant)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    if maps:
        fig.colorbar(image, ax=axes[1:].ravel().tolist(), label="entropy left", shrink=0.8)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder of the run directories and the report")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at the same time")
    parser.add_argument("--report", action="store_true", help="only evaluate finished runs")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="extra override for new runs, e.g. total_env_steps=20000")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        exit_with_error(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out)
    failed = [] if args.report else train_all(
        {run_dir(out, v, s): train_command(out, v, s, tuple(args.set)) for v in VARIANTS for s in args.seeds},
        args.jobs, finished)
    text = report(out, args.seeds)
    print(text, end="")
    exit_if_failed(failed)
    return text


if __name__ == "__main__":
    main()
