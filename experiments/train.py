"""Train DDDQN / Rainbow on the mapping env; resumable, with periodic validation.

    python -m experiments.train --config cpu --out runs/cpu --minutes 85
    python -m experiments.train --config cpu --out runs/cpu --resume          # continue exactly
    python -m experiments.train --config tiny --steps 4000 --set lr=3e-4 --set torso=deep --out runs/t

The run directory holds:
  config.json            the resolved TrainConfig (the run's identity; --resume reads it)
  metrics.jsonl          one line per chunk: env_steps, updates, steps/s, training-episode stats
  eval.jsonl             one line per validation: Table-1 rows after 50 steps and at the end
  training_curve.png     litter found per episode (training) and on the validation maps
  checkpoints/ckpt-*/    the whole TrainState (params, target, Adam, replay, env states, key)
  policy/ckpt-*/         the online network only, for `agents.train.policy_from_run`

Resuming restores the state of the last checkpoint (if it is damaged, the
older intact one kept beside it, with a warning) and truncates the metric
files to what they were at that checkpoint, so the resumed run continues
exactly as an uninterrupted one. If no checkpoint is intact the command stops
with an error and leaves every file of the run as it is. `--steps` / `--minutes` bound this
invocation: the run stops at a chunk boundary, checkpoints and exits (a
later --resume continues; a larger --steps extends total_env_steps).

Training maps: the training split of the shipped real maps (67 maps x 8
dihedral orientations); validation: the 40 held-out maps, with the protocol
of `experiments.evaluate` (centre start, collisions forbidden, oscillation
breaker).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from agents.checkpoint import CheckpointError, checkpoints_newest_first, latest_checkpoint, load_latest, save_checkpoint
from agents.config import PRESETS, TrainConfig, apply_overrides, get_config
from agents.train import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    POLICY_DIR,
    GreedyQ,
    bytes_per_transition,
    make_train,
    summarize_chunk,
)
from mapping_jax.cli import exit_with_error, plain_warnings

METRICS_FILE = "metrics.jsonl"
EVAL_FILE = "eval.jsonl"
PLOT_FILE = "training_curve.png"


def training_maps(config: TrainConfig):
    """(train bank, validation bank) for the config's env: the shipped split of experiments.evaluate."""
    from mapping_jax.maps import shipped_split

    return shipped_split(config.env_params())


def _truncate_lines(path: Path, n_lines: int) -> None:
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:n_lines]))


def _count_lines(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.exists() else 0


def _json_safe(value: Any) -> Any:
    """NaN and inf (no episode ended in a chunk, no update yet) become None: strict JSON has no NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


def _append_json(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(_json_safe(record), allow_nan=False) + "\n")


def validate(config: TrainConfig, apply_fn: GreedyQ, variables, maps) -> dict[str, Any]:
    """Greedy policy (noise off, breaker on) on the validation maps; Table-1 style rows."""
    from agents.policies import q_policy, with_breaker
    from experiments.evaluate import evaluate

    policy = with_breaker(q_policy(apply_fn, variables, name=config.name))
    params = config.eval_env_params()
    results = evaluate(policy, params, maps, episodes=config.eval_episodes, steps=params.max_steps, seed=0)
    summary = results.summary()
    return {"after_50": summary["after_50"], "end": summary["end"],
            "illegal_requests_per_episode": summary["illegal_requests_per_episode"]}


def plot_curves(run_dir: Path) -> None:
    """training_curve.png: training-episode litter and validation litter vs env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [json.loads(l) for l in (run_dir / METRICS_FILE).read_text().splitlines()] if (run_dir / METRICS_FILE).exists() else []
    evals = [json.loads(l) for l in (run_dir / EVAL_FILE).read_text().splitlines()] if (run_dir / EVAL_FILE).exists() else []
    n_panels = (2 if metrics else 0) + (1 if evals else 0)  # no empty panel for missing data
    fig, axes = plt.subplots(1, max(1, n_panels), figsize=(5 * max(1, n_panels), 4), squeeze=False)
    axes = list(axes[0])
    if metrics:
        steps = np.array([m["env_steps"] for m in metrics])
        litter = np.array([m["litter_found"] for m in metrics], dtype=float)  # null -> NaN
        ok = np.isfinite(litter)
        axes[0].plot(steps[ok], litter[ok], ".", ms=3, alpha=0.5, label="per chunk")
        if ok.sum() >= 5:
            k = max(1, ok.sum() // 20)
            smooth = np.convolve(litter[ok], np.ones(k) / k, mode="valid")
            axes[0].plot(steps[ok][k - 1:], smooth, "-", label=f"mean of {k}")
        axes[0].set_title("training episodes: litter found at episode end")
        axes[0].set_xlabel("env steps")
        axes[0].legend()
        loss = np.array([m["loss"] for m in metrics], dtype=float)
        axes[1].plot(steps, loss, "-", lw=1)
        axes[1].set_title("loss")
        axes[1].set_yscale("log")
        axes[1].set_xlabel("env steps")
    if evals:
        steps = np.array([e["env_steps"] for e in evals], dtype=float)  # floats: scientific tick labels
        axes[-1].errorbar(steps, [e["end"]["mean"] for e in evals], yerr=[e["end"]["std"] for e in evals],
                          fmt="o-", label="at end")
        axes[-1].errorbar(steps, [e["after_50"]["mean"] for e in evals], yerr=[e["after_50"]["std"] for e in evals],
                          fmt="s-", label="after 50 steps")
        axes[-1].set_title("validation maps: litter found (greedy + breaker)")
        axes[-1].set_xlabel("env steps")
        axes[-1].legend()
    fig.tight_layout()
    fig.savefig(run_dir / PLOT_FILE, dpi=100)
    plt.close(fig)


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
        config = TrainConfig.from_json(saved.read_text())
        if args.config and args.config != config.name:
            raise ValueError(f"--resume: {out} holds a {config.name!r} run, not {args.config!r}")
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
        overrides.append(f"total_env_steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if overrides:
        config = apply_overrides(config, overrides)
    return config, resuming


def train(config: TrainConfig, out: Path, resuming: bool, minutes: float | None = None,
          progress: bool = True, evaluate: bool = True) -> dict[str, Any]:
    """Run (or continue) training into `out`; returns the last chunk's metrics record."""
    from tqdm.auto import tqdm

    out.mkdir(parents=True, exist_ok=True)
    (out / CONFIG_FILE).write_text(config.to_json())
    train_maps, val_maps = training_maps(config)
    fns = make_train(config, train_maps)
    apply_fn = GreedyQ(fns.network)

    key = jax.random.PRNGKey(config.seed)
    if resuming:  # the state's structure is enough to load into (no need to build a fresh one)
        host_state, meta, path = load_latest(out / CHECKPOINT_DIR, jax.eval_shape(fns.init, key))
        state = jax.device_put(host_state)
        _truncate_lines(out / METRICS_FILE, meta["metrics_lines"])
        _truncate_lines(out / EVAL_FILE, meta["eval_lines"])
        print(f"resumed from {path} at env step {meta['env_steps']}", flush=True)
    else:
        state = fns.init(key)
        for name in (METRICS_FILE, EVAL_FILE):
            (out / name).unlink(missing_ok=True)

    def checkpoint(state) -> None:
        iteration = int(jax.device_get(state.iteration))
        meta = dict(iteration=iteration, env_steps=int(jax.device_get(state.env_steps)),
                    metrics_lines=_count_lines(out / METRICS_FILE), eval_lines=_count_lines(out / EVAL_FILE))
        save_checkpoint(out / CHECKPOINT_DIR, state, meta, tag=iteration, keep=config.keep_checkpoints)
        save_checkpoint(out / POLICY_DIR, state.variables, meta, tag=iteration, keep=1)
        plot_curves(out)

    env_steps = int(jax.device_get(state.env_steps))
    chunks_done = env_steps // config.env_steps_per_chunk
    deadline = None if minutes is None else time.time() + 60.0 * minutes
    record: dict[str, Any] = {}
    bar = tqdm(total=config.num_chunks * config.env_steps_per_chunk, initial=env_steps, unit="step",
               disable=not progress, dynamic_ncols=True, desc=config.name)
    last_saved = chunks_done
    last_litter = "-"  # litter of the last chunk in which episodes ended (most chunks end none)
    try:
        while chunks_done < config.num_chunks:
            if deadline is not None and time.time() > deadline:
                bar.write(f"time budget of {minutes} min reached")
                break
            t0 = time.time()
            state, metrics = fns.chunk(state)
            summary = summarize_chunk(metrics)
            elapsed = time.time() - t0
            chunks_done += 1
            env_steps = chunks_done * config.env_steps_per_chunk
            record = dict(env_steps=env_steps, updates=int(jax.device_get(state.updates)), chunk_seconds=elapsed,
                          env_steps_per_s=config.env_steps_per_chunk / elapsed,
                          updates_per_s=summary["updates_in_chunk"] / elapsed, **summary)
            _append_json(out / METRICS_FILE, record)
            bar.update(config.env_steps_per_chunk)
            if math.isfinite(summary["litter_found"]):
                last_litter = f"{summary['litter_found']:.1f}"
            bar.set_postfix(sps=f"{record['env_steps_per_s']:.0f}", ups=f"{record['updates_per_s']:.1f}",
                            litter=last_litter, eps=f"{summary['epsilon']:.2f}",
                            loss=f"{summary['loss']:.3f}")
            previous = env_steps - config.env_steps_per_chunk
            if (evaluate and config.eval_every_env_steps
                    and env_steps // config.eval_every_env_steps > previous // config.eval_every_env_steps):
                t_eval = time.time()
                result = validate(config, apply_fn, state.variables, val_maps)
                result = dict(env_steps=env_steps, seconds=time.time() - t_eval, **result)
                _append_json(out / EVAL_FILE, result)
                bar.write(f"[eval @ {env_steps}] litter after 50: {result['after_50']['mean']:.1f}, "
                          f"at end: {result['end']['mean']:.1f} ({result['end']['percent']:.0f}%)")
            if config.checkpoint_every_chunks and chunks_done % config.checkpoint_every_chunks == 0:
                checkpoint(state)
                last_saved = chunks_done
    except KeyboardInterrupt:
        print("interrupted: the state of the last completed chunk is saved", flush=True)
    finally:
        bar.close()
    if chunks_done != last_saved or not latest_checkpoint(out / CHECKPOINT_DIR):
        checkpoint(state)
    if chunks_done >= config.num_chunks and evaluate:
        final = validate(config, apply_fn, state.variables, val_maps)
        (out / "final_eval.json").write_text(json.dumps(dict(env_steps=env_steps, **final), indent=1))
        print(f"final validation: after 50 steps {final['after_50']['mean']:.1f}, "
              f"at end {final['end']['mean']:.1f} litter", flush=True)
    return record


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=sorted(PRESETS), help="preset name (required for a new run)")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--steps", type=int, help="total env steps (overrides total_env_steps)")
    parser.add_argument("--minutes", type=float, help="wall-clock budget of this invocation; stops at a chunk boundary")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any TrainConfig field (repeatable)")
    parser.add_argument("--no-eval", action="store_true", help="skip the periodic validation")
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
    print(config.to_json(), flush=True)
    print(f"replay: {config.buffer_rows} rows x {config.num_envs} envs, "
          f"{bytes_per_transition(config)} bytes/transition, "
          f"{bytes_per_transition(config) * config.buffer_rows * config.num_envs / 2**20:.0f} MiB", flush=True)
    try:
        train(config, Path(args.out), resuming, minutes=args.minutes, progress=not args.no_progress,
              evaluate=not args.no_eval)
    except CheckpointError as error:  # every checkpoint damaged: the run's files are left as they are
        exit_with_error(f"{error}; the run's files were left untouched")


if __name__ == "__main__":
    main()
