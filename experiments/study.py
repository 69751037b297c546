"""The learning study: variants of the `cpu` preset, several seeds each, one table.

    python -m experiments.study --out runs/study --variants global egocentric --seeds 0 1
    python -m experiments.study --out runs/study --report            # the table only

Every variant is the `cpu` preset with a few `--set` overrides (`VARIANTS`)
and the study schedule (`SCHEDULE`, the same env-step budget for every
variant); a finalist (`FINALS`) is a preset on its own full schedule:

    python -m experiments.study --out runs/final --variants cpu_value --seeds 0 1 2 --jobs 3

Each (variant, seed) is one `experiments.train` run in
`OUT/<variant>_s<seed>`: finished runs are skipped, interrupted ones resume
bit for bit (`--resume`). `--jobs 2` trains two runs at a time.

The report evaluates each run's final policy with the README protocol (the
40 held-out maps, centre start, collisions forbidden, oscillation breaker),
caches the curve in `<run>/study_eval.json`, and writes `OUT/study.md`: per
variant the litter found after 25 / 50 / 100 / 200 / 350 / 400 steps as mean
+- std over seeds, with the env steps, updates and training minutes reached
(from `metrics.jsonl`, so variants of different speed can be compared at
equal wall-clock too), then the lawn mower, greedy information gain and the
planner on the same maps, litter and noise (`OUT/baselines.json`); and
`OUT/study.png`: every variant's mean curve with its min-max band over seeds,
and the baselines' mean curves.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mapping_jax.cli import exit_with_error

STEPS = (25, 50, 100, 200, 350, 400)

# The study budget: 600k env steps with the cpu preset's schedule scaled to it.
SCHEDULE = ("total_env_steps=600000", "theta_decay_steps=300000", "exploration_off_step=480000",
            "eval_every_env_steps=100000")

VARIANTS: dict[str, tuple[str, ...]] = {
    "global": (),  # the cpu preset as it is
    "egocentric": ("view=egocentric",),
    "ego_stagger": ("view=egocentric", "stagger_starts=true"),
    "ego_value": ("view=egocentric_value", "stagger_starts=true"),  # plus the value channel
}

# Finalists: presets trained on their own (full) schedule, `--config NAME` and the seed only.
FINALS = ("cpu_value",)


def run_dir(out: Path, variant: str, seed: int) -> Path:
    return out / f"{variant}_s{seed}"


def train_command(out: Path, variant: str, seed: int) -> list[str]:
    """The `experiments.train` command of one run (new or resumed)."""
    path = run_dir(out, variant, seed)
    command = [sys.executable, "-m", "experiments.train", "--out", str(path), "--no-progress"]
    if (path / "config.json").exists():
        return command + ["--resume"]
    if variant in FINALS:
        return command + ["--config", variant, "--set", f"seed={seed}"]
    sets = [f"seed={seed}", *SCHEDULE, *VARIANTS[variant]]
    return command + ["--config", "cpu"] + [arg for s in sets for arg in ("--set", s)]


def finished(path: Path) -> bool:
    return (path / "final_eval.json").exists()


def train_all(out: Path, variants: list[str], seeds: list[int], jobs: int) -> None:
    """Train every unfinished (variant, seed), `jobs` at a time; logs in `<run>.log`."""
    pending = [(v, s) for v in variants for s in seeds if not finished(run_dir(out, v, s))]
    running: list[subprocess.Popen] = []
    out.mkdir(parents=True, exist_ok=True)
    while pending or running:
        running = [p for p in running if p.poll() is None]
        while pending and len(running) < jobs:
            variant, seed = pending.pop(0)
            command = train_command(out, variant, seed)
            print(" ".join(command[1:]), flush=True)
            with open(run_dir(out, variant, seed).with_suffix(".log"), "a") as log:  # the child keeps its copy
                running.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT))
        time.sleep(5)


BASELINES = ("lawnmower", "greedy", "planner")


def _litter(results) -> dict:
    """The mean litter found after each of STEPS and the mean curve over steps 0..T."""
    return dict(litter={str(t): results.row(t)["mean"] for t in STEPS},
                curve=results.litter_found.mean(axis=0).round(4).tolist())


def run_curve(path: Path) -> dict:
    """Litter-found statistics of a run's final policy (cached in study_eval.json)."""
    cache = path / "study_eval.json"
    if cache.exists() and "curve" in json.loads(cache.read_text()):
        return json.loads(cache.read_text())
    from agents.evaluation import evaluate
    from agents.policies import with_breaker
    from agents.runs import load_config, policy_from_run, training_maps

    _, validation = training_maps(load_config(path))
    policy, params = policy_from_run(path)
    results = evaluate(with_breaker(policy), params, validation, episodes=40, seed=0)
    metrics = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
    record = dict(
        env_steps=metrics[-1]["env_steps"], updates=metrics[-1]["updates"],
        minutes=sum(m["chunk_seconds"] for m in metrics) / 60.0,
        **_litter(results),
    )
    cache.write_text(json.dumps(record, indent=1))
    return record


def baseline_curves(out: Path, run: Path) -> dict[str, dict]:
    """The non-learned agents (`BASELINES`) on the same maps, litter and noise as `run`'s evaluation
    (README protocol, no oscillation breaker), cached in OUT/baselines.json."""
    cache = out / "baselines.json"
    if cache.exists():
        return json.loads(cache.read_text())
    from agents.evaluation import evaluate
    from agents.policies import builtin_policy
    from agents.runs import load_config, training_maps

    config = load_config(run)
    _, validation = training_maps(config)
    params = config.env.eval_params()
    records = {name: _litter(evaluate(builtin_policy(name, params), params, validation, episodes=40, seed=0))
               for name in BASELINES}
    cache.write_text(json.dumps(records))
    return records


def report(out: Path, variants: list[str], seeds: list[int]) -> str:
    """Markdown table, one row per variant: mean +- std over its finished seeds."""
    header = ("| variant | overrides | seeds | " + " | ".join(f"@{t}" for t in STEPS)
              + " | env steps | updates | train min |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    curves, first_run = {}, None
    for variant in variants:
        paths = [run_dir(out, variant, s) for s in seeds if finished(run_dir(out, variant, s))]
        runs = [run_curve(path) for path in paths]
        if not runs:
            continue
        first_run = first_run or paths[0]
        curves[f"{variant} ({len(runs)} seeds)"] = np.array([r["curve"] for r in runs])
        cells = []
        for t in STEPS:
            values = np.array([r["litter"][str(t)] for r in runs])
            cells.append(f"{values.mean():.1f} ± {values.std():.1f}")
        mean = lambda key: np.mean([r[key] for r in runs])
        overrides = f"(preset {variant})" if variant in FINALS else " ".join(VARIANTS[variant]) or "(cpu preset)"
        lines.append(f"| {variant} | {overrides} | {len(runs)} | "
                     + " | ".join(cells) + f" | {mean('env_steps'):.0f} | {mean('updates'):.0f} | {mean('minutes'):.0f} |")
    if first_run is not None:
        for name, record in baseline_curves(out, first_run).items():
            lines.append(f"| (baseline) {name} | – | – | " + " | ".join(f"{record['litter'][str(t)]:.1f}" for t in STEPS)
                         + " | – | – | – |")
            curves[name] = np.array([record["curve"]])
        from agents.plots import plot_litter_overlay

        plot_litter_overlay(curves, out / "study.png")
    text = "\n".join(lines) + "\n\n" + validation_table(out, variants, seeds)
    (out / "study.md").write_text(text)
    return text


def validation_table(out: Path, variants: list[str], seeds: list[int]) -> str:
    """Periodic validation (eval.jsonl: after 50 steps / at the end) of every run, finished or not, by env steps."""
    curves = {}
    for variant in variants:
        for seed in seeds:
            path = run_dir(out, variant, seed) / "eval.jsonl"
            if path.exists():
                records = [json.loads(line) for line in path.read_text().splitlines()]
                curves[f"{variant}_s{seed}"] = {r["env_steps"]: r for r in records}
    if not curves:
        return ""
    steps = sorted({s for curve in curves.values() for s in curve})
    lines = ["| run | " + " | ".join(f"{s // 1000}k" for s in steps) + " |", "|" + "---|" * (len(steps) + 1)]
    for name, curve in curves.items():
        cells = [f"{curve[s]['after_50']['mean']:.1f} / {curve[s]['end']['mean']:.1f}" if s in curve else "–"
                 for s in steps]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "Validation during training (after 50 steps / at step 400, 40 held-out maps):\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="study directory (one run directory per variant and seed)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=[*VARIANTS, *FINALS],
                        help="study variants (the cpu preset, the study schedule) or finalist presets (their own schedule)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at the same time")
    parser.add_argument("--report", action="store_true", help="only evaluate finished runs and print the table")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        exit_with_error(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out)
    if not args.report:
        train_all(out, args.variants, args.seeds, args.jobs)
    print(report(out, args.variants, args.seeds), end="")


if __name__ == "__main__":
    main()
