"""Evaluate agents with the protocol of section 5 (`agents.evaluation`): the command line.

    python -m experiments.evaluate --agent lawnmower --preset large --episodes 40 --out runs/eval_lm
    python -m experiments.evaluate --compare lawnmower greedy random --preset small --out runs/cmp
    python -m experiments.evaluate --agent runs/cpu --preset large --set max_steps=200 --out runs/cpu/eval

`--agent` / `--compare` name built-in policies (lawnmower, random, greedy,
optionally +breaker) or trained run directories; `--maps` the evaluation
bank (validation, train, all, or a map file / folder); `--set FIELD=VALUE`
overrides an EnvParams field of the preset (typed, as the train command's
`--set`). Writes metrics.json, curves_<agent>.csv, plots and table.txt
(`agents.reports.write_report`). An ordinary mistake (a missing file, a folder
that is not a run, `--episodes 0`) ends in one `error:` line and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

from agents.overrides import parse_fields, split_assignment
from agents.evaluation import evaluate, record_episode
from agents.policies import BUILTIN, Policy, builtin_policy, with_breaker
from agents.provenance import environment
from agents.reports import table, write_report
from mapping_jax.cli import exit_with_error
from mapping_jax.maps import MapBank, default_bank, load_bank, shipped_split
from mapping_jax.types import EnvParams

# ---------------------------------------------------------------------------
# Agents and maps by name
# ---------------------------------------------------------------------------


def load_agent(spec: str, params: EnvParams, breaker: bool | None = None, mirror: bool | None = None) -> Policy:
    """A policy from its command-line name.

    Args:
      spec: "lawnmower", "random", "greedy", "planner" or "planner:H" (horizon H; optionally "+breaker"), or the path
        of a trained run directory, loaded with `agents.runs.policy_from_run`.
      params: the env the policy will act in (a checkpoint must match its grid and actions).
      breaker: wrap with the oscillation breaker; None = the paper's protocol
        (on for trained agents, section 5.2; off for the built-in policies).
      mirror: a trained agent's Q averaged over the map's mirrors (`agents.symmetry`); None = as its run says
        (`network.mirror_acting`). The built-in policies ignore it.
    """
    if spec.partition("+")[0].partition(":")[0] in BUILTIN:
        policy = builtin_policy(spec, params)
        return with_breaker(policy) if breaker and not spec.endswith("+breaker") else policy
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(
            f"agent {spec!r} is neither a built-in policy ({', '.join(BUILTIN)}) nor an existing run directory"
        )
    if not path.is_dir():
        raise ValueError(f"agent {spec!r} is a file; a trained agent is given by its run directory")
    from agents.runs import policy_from_run

    policy, run_params = policy_from_run(path, mirror=mirror)
    for field in ("grid_shape", "action_set", "ray_accuracy", "n_beams"):
        if getattr(run_params, field) != getattr(params, field):
            raise ValueError(
                f"the agent in {spec!r} was trained with {field}={getattr(run_params, field)!r}, "
                f"the evaluation env has {getattr(params, field)!r} (choose the matching --preset)"
            )
    policy = policy._replace(name=path.name if policy.name == "policy" else policy.name)
    return with_breaker(policy) if (breaker is None or breaker) else policy


def resolve_maps(spec: str, params: EnvParams) -> MapBank:
    """The evaluation maps of `--maps`.

    "validation": the held-out split of the shipped real maps (`shipped_split`);
    "train": its training part; "all": the 107 distinct shipped maps;
    otherwise a map file or a folder of map files (.xyz, images, .npy/.npz),
    loaded in sorted order by `mapping_jax.maps.load_bank`.
    """
    if spec == "validation":
        return shipped_split(params)[1]
    if spec == "train":
        return shipped_split(params)[0]
    if spec in ("all", "default"):
        return default_bank(params, augment=False)
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"--maps {spec!r}: not validation/train/all, nor an existing map file or folder")
    return load_bank(path, params, augment=False)


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Evaluate agents with the protocol of section 5 (Table 1, Figures 12/14/19/20).",
    )
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--agent", help=f"{'|'.join(BUILTIN)} (planner:H: horizon H; optionally +breaker) or a trained run directory")
    who.add_argument("--compare", nargs="+", metavar="AGENT", help="several agents, one table and overlaid plot")
    parser.add_argument("--preset", choices=("small", "large"), default="large")
    parser.add_argument("--maps", default="validation",
                        help="'validation' (the 40 held-out shipped maps, default), 'train', 'all', or a map file/folder")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override an EnvParams field of the preset, e.g. --set 'grid_shape=(16, 16, 24)'")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--steps", type=int, default=None, help="steps per episode (default: the preset's max_steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--breaker", choices=("auto", "on", "off"), default="auto",
                        help="oscillation breaker: auto = on for trained agents only (section 5.2)")
    parser.add_argument("--mirror", choices=("auto", "on", "off"), default="auto",
                        help="a trained agent's Q averaged over the map's 4 mirrors: auto = as its run's "
                             "network.mirror_acting says")
    parser.add_argument("--episode-view", type=int, default=0, help="episode shown in the trajectory/voxel plots")
    parser.add_argument("--gif", action="store_true", help="also write an animated GIF of that episode per agent")
    parser.add_argument("--chunk", type=int, default=50, help="steps per jitted scan (progress granularity)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """{"field": value} of EnvParams fields from "field=value" strings, each parsed by the field's type."""
    return parse_fields(EnvParams, dict(split_assignment(item) for item in items), "EnvParams")


def check_arguments(args: argparse.Namespace) -> None:
    """Raise a ValueError naming the first impossible count among the arguments."""
    for name in ("episodes", "steps", "chunk"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name} must be >= 1, got {value}")
    if not 0 <= args.episode_view < args.episodes:
        raise ValueError(f"--episode-view must be an episode in 0..{args.episodes - 1}, got {args.episode_view}")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The command line; an ordinary mistake ends in one `error:` line and exit status 2."""
    args = build_parser().parse_args(argv)
    try:
        check_arguments(args)
        return run(args)
    except (ValueError, OSError) as error:  # MapFormatError is a ValueError; FileNotFoundError an OSError
        exit_with_error(error)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate the agents of the parsed command line and write the report."""
    try:
        overrides = parse_overrides(args.overrides)
        params = EnvParams.preset(args.preset, **overrides)
    except ValueError as error:
        raise ValueError(f"--set: {error}") from None
    maps = resolve_maps(args.maps, params)
    steps = params.max_steps if args.steps is None else args.steps
    breaker = {"auto": None, "on": True, "off": False}[args.breaker]
    mirror = {"auto": None, "on": True, "off": False}[args.mirror]
    specs = args.compare or [args.agent]
    results, gifs = [], {}
    for spec in specs:
        policy = load_agent(spec, params, breaker=breaker, mirror=mirror)
        r = evaluate(policy, params, maps, args.episodes, steps, args.seed,
                     chunk=args.chunk, progress=not args.no_progress)
        results.append(r)
        if args.gif:
            gifs[r.name] = record_episode(policy, params, maps, args.episode_view, steps, args.seed)
    config = {
        "agents": specs, "preset": args.preset, "overrides": overrides, "maps": args.maps, "n_maps": int(maps.heights.shape[0]),
        "episodes": args.episodes, "steps": steps, "seed": args.seed, "breaker": args.breaker,
        "mirror": args.mirror,
        "collision_mode": "forbid", "litter_per_map": params.litter_count,
        "belief_threshold": params.belief_threshold,
        "environment": environment(),  # what the numbers were computed with (agents.provenance)
    }
    metrics = write_report(results, args.out, config, episode=args.episode_view, gif=gifs)
    print(f"{args.preset} preset, {args.episodes} episodes on {maps.heights.shape[0]} maps ({args.maps}), "
          f"{steps} steps, seed {args.seed}")
    print(table(results))
    print(f"wrote {args.out}/metrics.json, curves_*.csv and plots")
    return metrics


if __name__ == "__main__":
    main(sys.argv[1:])
