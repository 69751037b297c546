"""Train DDDQN / Rainbow (`agents.runs.train`): the command line; resumable, with periodic validation.

    python -m experiments.train --config cpu --out runs/cpu --minutes 85
    python -m experiments.train --config cpu --out runs/cpu --resume          # continue exactly
    python -m experiments.train --config tiny --steps 4000 --set lr=3e-4 --set torso=deep --out runs/t
    python -m experiments.train --config coverage --out runs/coverage          # the 2D coverage gridworld

`--set KEY=VALUE` overrides a config field: `part.field` (`replay.n_step=5`),
or a field name only one part has (`lr`, `torso`); `none` switches off a
field that can be off (`exploration.off_step=none`). The run directory's
layout is described in `agents.runs`. `--steps` / `--minutes` bound this
invocation: the run stops at a chunk boundary, checkpoints and exits (a later
--resume continues; a larger --steps extends total_env_steps).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.checkpoint import latest_checkpoint
from agents.config import TrainConfig
from agents.overrides import apply_overrides
from agents.envs import make_env
from agents.presets import PRESETS, get_config
from agents.replay import bytes_per_transition
from agents.runs import CHECKPOINT_DIR, CONFIG_FILE, load_config, train, training_maps


def resolve_config(args: argparse.Namespace) -> tuple[TrainConfig, bool]:
    """The run's config: from `out/config.json` when resuming, else preset + overrides. (config, resuming)."""
    out = Path(args.out)
    saved = out / CONFIG_FILE
    resuming = bool(args.resume) and saved.exists() and latest_checkpoint(out / CHECKPOINT_DIR) is not None
    if resuming:
        config = load_config(out)
        if args.config and args.config != config.name:
            raise ValueError(f"--resume: {out} holds a {config.name!r} run, not {args.config!r}")
    else:
        if not args.config:
            raise ValueError("--config is required for a new run")
        if saved.exists() and not args.resume:
            raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        config = get_config(args.config)
    overrides = list(args.set or [])
    if args.steps is not None:
        overrides.append(f"schedule.total_env_steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if overrides:
        config = apply_overrides(config, overrides)
    return config, resuming


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=sorted(PRESETS), help="preset name (required for a new run)")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--steps", type=int, help="total env steps (overrides total_env_steps)")
    parser.add_argument("--minutes", type=float, help="wall-clock budget of this invocation; stops at a chunk boundary")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field, e.g. replay.n_step=5 or lr=1e-4 (repeatable)")
    parser.add_argument("--no-eval", action="store_true", help="skip the periodic validation")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        config, resuming = resolve_config(args)
    except (ValueError, FileExistsError) as error:
        sys.exit(f"error: {error}")
    print(config.to_json(), flush=True)
    env = make_env(config.env, training_maps(config)[0])
    size = bytes_per_transition(config, env)
    print(f"replay: {config.buffer_rows} rows x {config.schedule.num_envs} envs, {size} bytes/transition, "
          f"{size * config.buffer_rows * config.schedule.num_envs / 2**20:.0f} MiB", flush=True)
    train(config, Path(args.out), resuming, minutes=args.minutes, progress=not args.no_progress,
          evaluate=not args.no_eval)


if __name__ == "__main__":
    main()
