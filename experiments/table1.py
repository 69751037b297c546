"""Table 1 of the paper at a CPU budget: every row, one command, resumable, the paper's numbers beside ours.

    python -m experiments.table1 --out runs/table1 --env-steps 1000000 --seeds 0 1 --jobs 2
    python -m experiments.table1 --out runs/table1 --env-steps 1000000 --seeds 0 1 --report   # the table only
    python -m experiments.table1 --out runs/table1 --rows large/LM "large/Deep Rainbow l=1 h=100" ...

`ROWS` are the rows of the paper's Table 1 (both maps) plus our best preset.
A learned row is its preset (the paper's hyper-parameters, `agents.presets`)
with the schedule scaled to the budget of `--env-steps` N (`budget_sets`):
the paper trains 10M steps, decays theta and switches exploration off at 5M
(DDDQN: never) and starts learning at 50k, so here total N, decay and off at
N / 2, learning from N / 200; the replay keeps its 1.5M rows unless N is
smaller. "ours" is a preset trained on its own schedule (`--env-steps` does
not apply). Each
(row, seed) is one `experiments.train` run in `OUT/<map>/<slug>_s<seed>`:
finished runs are skipped, interrupted ones resume bit for bit.

The report evaluates every finished run with the README protocol (held-out
maps, centre start, collisions forbidden, oscillation breaker, the map's
episode length: 800 steps on the small map, 400 on the large), the lawn
mower on the same maps, litter and noise, and writes `OUT/table1.md`:
litter found after 50 steps and at the end, mean +- std over seeds, the env
steps each row reached, and the paper's numbers (`PAPER`, Table 1) beside.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from agents.runner import exit_if_failed, finished, run_command, train_all
from experiments.study import baselines, run_curve
from mapping_jax.cli import exit_with_error


class Row(NamedTuple):
    map: str  # "small" or "large"
    name: str  # the paper's row name (Table 1), or ours
    preset: str | None  # None: the lawn mower
    sets: tuple[str, ...] = ()  # overrides on top of the preset


ROWS = (
    Row("small", "LM", None),
    Row("small", "DDDQN l=10 h=100", "dddqn_small"),
    Row("small", "Deep Rainbow l=1 h=25 collision-free", "rainbow_large_collision_free", ("env.preset=small",)),
    Row("large", "LM", None),
    Row("large", "Deep Rainbow l=1 no entropy", "rainbow_large_no_entropy"),
    Row("large", "Deep Rainbow l=1 h=10", "rainbow_large_h10"),
    Row("large", "Deep Rainbow l=1 h=100", "rainbow_large_h100"),
    Row("large", "Shallow Rainbow l=1 h=100", "rainbow_large_shallow"),
    Row("large", "Deep Rainbow l=1 h=25 collision-free", "rainbow_large_collision_free"),
    Row("large", "ours: cpu_deep_short", "cpu_deep_short"),  # not in PAPER: trained on its own schedule
)

# The paper's Table 1: litter after 50 steps and at the end of the episode (of 63).
PAPER = {
    ("small", "LM"): (14.5, 62.0),
    ("small", "DDDQN l=10 h=100"): (16.9, 35.5),
    ("small", "Deep Rainbow l=1 h=25 collision-free"): (30.1, 56.4),
    ("large", "LM"): (4.5, 52.7),
    ("large", "Deep Rainbow l=1 no entropy"): (17.2, 39.3),
    ("large", "Deep Rainbow l=1 h=10"): (15.6, 48.2),
    ("large", "Deep Rainbow l=1 h=100"): (19.3, 46.3),
    ("large", "Shallow Rainbow l=1 h=100"): (11.9, 36.8),
    ("large", "Deep Rainbow l=1 h=25 collision-free"): (24.4, 55.4),
}


def row_id(row: Row) -> str:
    return f"{row.map}/{row.name}"


def run_dir(out: Path, row: Row, seed: int) -> Path:
    return out / row.map / f"{re.sub(r'[^a-z0-9]+', '_', row.name.lower()).strip('_')}_s{seed}"


def budget_sets(env_steps: int, exploration_off: bool = True) -> tuple[str, ...]:
    """The paper's schedule (10M steps, theta and exploration over 5M, learning from 50k) scaled to `env_steps`;
    `exploration_off=False` for a run whose exploration never stops (the paper's DDDQN)."""
    half = env_steps // 2
    return (f"total_env_steps={env_steps}", f"decay_steps={half}", *([f"off_step={half}"] if exploration_off else []),
            f"learning_starts={max(1_000, env_steps // 200)}", f"buffer_size={min(1_500_000, env_steps)}")


def train_command(out: Path, row: Row, seed: int, env_steps: int) -> list[str]:
    """The `experiments.train` command of one learned run (new or resumed)."""
    from agents.presets import get_config

    paper_row = (row.map, row.name) in PAPER  # the paper's schedule scaled to the budget; ours keeps its own
    exploration_off = get_config(row.preset).exploration.off_step is not None
    sets = [f"seed={seed}", *row.sets, *(budget_sets(env_steps, exploration_off) if paper_row else ())]
    return run_command(run_dir(out, row, seed), row.preset, sets)


def lawnmower(row: Row) -> dict:
    """The lawn mower's litter found after 50 steps and at the end on the row's map (cached per map)."""
    from agents.presets import get_config

    config = get_config("dddqn_small" if row.map == "small" else "rainbow_large")  # the paper's env of that map
    results = baselines(config, ["lawnmower"])["lawnmower"]
    return dict(after_50=results.row(50)["mean"], end=results.row(config.env.eval_params().max_steps)["mean"])


def report(out: Path, rows: list[Row], seeds: list[int]) -> str:
    """Markdown table: per row, ours (mean +- std over finished seeds) and the paper's, after 50 and at the end."""
    lines = ["| map | row | seeds | env steps | after 50 | at the end | paper after 50 | paper at the end |",
             "|---|---|---|---|---|---|---|---|"]
    cache = out / "lawnmower.json"
    mowers = json.loads(cache.read_text()) if cache.exists() else {}
    for row in rows:
        paper = PAPER.get((row.map, row.name), ("–", "–"))
        if row.preset is None:
            if row.map not in mowers:
                mowers[row.map] = lawnmower(row)
                out.mkdir(parents=True, exist_ok=True)
                cache.write_text(json.dumps(mowers))
            ours, n, steps = ([mowers[row.map]["after_50"]], [mowers[row.map]["end"]]), "–", "–"
        else:
            runs = [run_curve(run_dir(out, row, s)) for s in seeds if finished(run_dir(out, row, s))]
            if not runs:
                continue
            ours = ([r["curve"][50] for r in runs], [r["curve"][-1] for r in runs])
            n, steps = len(runs), f"{np.mean([r['env_steps'] for r in runs]):.0f}"
        cells = [f"{np.mean(v):.1f} ± {np.std(v):.1f}" if len(v) > 1 else f"{v[0]:.1f}" for v in ours]
        lines.append(f"| {row.map} | {row.name} | {n} | {steps} | {cells[0]} | {cells[1]} | {paper[0]} | {paper[1]} |")
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "table1.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.table1", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="one run directory per (row, seed) below it")
    parser.add_argument("--env-steps", type=int, default=1_000_000, help="budget of every paper row (not ours)")
    parser.add_argument("--rows", nargs="+", default=[row_id(r) for r in ROWS], metavar="MAP/NAME",
                        help="rows to train and report (default: all)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at the same time")
    parser.add_argument("--report", action="store_true", help="only evaluate finished runs and print the table")
    args = parser.parse_args(argv)
    by_id = {row_id(r): r for r in ROWS}
    unknown = [r for r in args.rows if r not in by_id]
    if unknown:
        exit_with_error(f"--rows: unknown row(s) {', '.join(map(repr, unknown))}; rows are {', '.join(map(repr, by_id))}")
    if args.env_steps < 1_000 or args.jobs < 1:
        exit_with_error(f"--env-steps must be >= 1000 and --jobs >= 1, got {args.env_steps} and {args.jobs}")
    rows = [by_id[r] for r in args.rows]
    failed = [] if args.report else train_all(
        {run_dir(args.out, r, s): train_command(args.out, r, s, args.env_steps)
         for r in rows if r.preset is not None for s in args.seeds}, args.jobs)
    print(report(args.out, rows, args.seeds), end="")
    exit_if_failed(failed)


if __name__ == "__main__":
    main()
