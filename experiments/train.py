"""Train DDDQN / Rainbow (`agents.runs.train`): the command line; resumable, with periodic validation.

    python -m experiments.train --config cpu --out runs/cpu --minutes 85
    python -m experiments.train --config cpu --out runs/cpu --resume          # continue exactly
    python -m experiments.train --config tiny --steps 4000 --set lr=3e-4 --set torso=deep --out runs/t
    python -m experiments.train --config coverage --out runs/coverage          # the 2D coverage gridworld
    python -m experiments.train --config cpu --out runs/cpu2 --devices 2       # data parallel, 2 devices
    python -m experiments.train --config cpu --out runs/c --devices 2 --coordinator host0:1234 \
        --num-processes 2 --process-id I                                       # 2 processes (run both)

`--set KEY=VALUE` overrides a config field: `part.field` (`replay.n_step=5`),
or a field name only one part has (`lr`, `torso`); `none` switches off a
field that can be off (`exploration.off_step=none`). The run directory's
layout is described in `agents.runs`. `--steps` / `--minutes` bound this
invocation: the run stops at a chunk boundary, checkpoints and exits (a later
--resume continues; a larger --steps extends total_env_steps). A damaged latest
checkpoint falls back to the older intact one (with a warning); if none is
intact the command stops with an error and leaves every file of the run as it
is. Ordinary mistakes end in one `error:` line and exit status 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

from agents.checkpoint import CheckpointError, checkpoints_newest_first
from agents.config import TrainConfig
from agents.overrides import apply_overrides
from agents.envs import make_env
from agents.presets import PRESETS, get_config
from agents.replay import bytes_per_transition
from agents.runs import CHECKPOINT_DIR, CONFIG_FILE, load_config, shape_only_maps, train
from mapping_jax.cli import exit_with_error, plain_warnings
from mapping_jax.parallel import ask_cpu_devices, start_processes


def resolve_config(args: argparse.Namespace) -> tuple[TrainConfig, bool]:
    """The run's config: from `out/config.json` when resuming, else preset + overrides. (config, resuming).

    `--resume` continues the run in `--out` if it holds one (config.json and a
    checkpoint folder; damaged checkpoints are handled when loading), or
    starts a new one where `--config` is given and `--out` holds no run.
    Raises ValueError / FileExistsError with the reason otherwise; never
    treats a run with damaged checkpoints as a new one.
    """
    out = Path(args.out)
    saved = out / CONFIG_FILE
    if args.resume and saved.exists():
        if not checkpoints_newest_first(out / CHECKPOINT_DIR):
            raise ValueError(f"--resume: {out} holds a run but no checkpoint to resume from (it stopped before its "
                             "first checkpoint); start again in a new --out")
        config = load_config(out)
        if args.config and args.config != config.name:
            raise ValueError(f"--resume: {out} holds a {config.name!r} run, not {args.config!r}")
        if args.devices is not None and args.devices != config.schedule.devices:
            raise ValueError(f"--resume: {out} was trained on {config.schedule.devices} device(s); it continues on "
                             f"as many (its replay is split that way), not on {args.devices}")
        resuming = True
    else:
        if args.resume and not args.config:
            raise ValueError(f"--resume: {out} holds no run to resume (no {CONFIG_FILE}); "
                             "start a new one with --config NAME")
        if not args.config:
            raise ValueError("--config is required for a new run")
        if saved.exists():
            raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        config = get_config(args.config)
        resuming = False
    overrides = list(args.set or [])
    if args.steps is not None:
        overrides.append(f"schedule.total_env_steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.devices is not None:
        overrides.append(f"schedule.devices={args.devices}")
    if overrides:
        config = apply_overrides(config, overrides)
    return config, resuming


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=sorted(PRESETS), help="preset name (required for a new run)")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--steps", type=int, help="total env steps (overrides total_env_steps)")
    parser.add_argument("--minutes", type=float, help="wall-clock budget of this invocation; stops at a chunk boundary")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--devices", type=int, help="XLA devices to learn on, data parallel (schedule.devices; "
                        "on the CPU one per core at most)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field, e.g. replay.n_step=5 or lr=1e-4 (repeatable)")
    parser.add_argument("--no-eval", action="store_true", help="skip the periodic validation")
    parser.add_argument("--coordinator", metavar="HOST:PORT", help="several processes (jax.distributed): "
                        "process 0's address; with --num-processes and --process-id")
    parser.add_argument("--num-processes", type=int)
    parser.add_argument("--process-id", type=int)
    parser.add_argument("--distributed", action="store_true", help="several processes, their settings read from "
                        "the cluster's environment (SLURM and similar), as jax.distributed.initialize() does")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    plain_warnings()
    if args.minutes is not None and not args.minutes > 0:
        exit_with_error(f"--minutes must be a positive number of minutes, got {args.minutes}")
    try:
        config, resuming = resolve_config(args)
    except (ValueError, FileExistsError) as error:
        exit_with_error(error)
    devices = config.schedule.devices
    several = args.distributed or any(v is not None for v in (args.coordinator, args.num_processes, args.process_id))
    if several:  # before JAX's first computation; each process brings its own devices
        try:
            start_processes(args.coordinator, args.num_processes, args.process_id)
        except ValueError as error:
            exit_with_error(error)
        if devices != jax.device_count():
            exit_with_error(f"schedule.devices={devices}, but the {jax.process_count()} processes have "
                            f"{jax.device_count()} devices in all: pass --devices {jax.device_count()}")
    elif devices > 1:
        ask_cpu_devices(devices)
    print(config.to_json(), flush=True)
    env = make_env(config.env, shape_only_maps(config))  # the replay's size needs shapes only
    size = bytes_per_transition(config, env)
    print(f"replay: {config.buffer_rows} rows x {config.schedule.num_envs} envs, {size} bytes/transition, "
          f"{size * config.buffer_rows * config.schedule.num_envs / 2**20:.0f} MiB", flush=True)
    try:
        train(config, Path(args.out), resuming, minutes=args.minutes, progress=not args.no_progress,
              evaluate=not args.no_eval)
    except CheckpointError as error:  # every checkpoint damaged: the run's files are left as they are
        exit_with_error(f"{error}; the run's files were left untouched")


if __name__ == "__main__":
    main()
