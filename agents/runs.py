"""Training runs on disk: the resumable training loop, run directories, trained policies.

    record = train(config, Path("runs/cpu"), resuming=False, minutes=60)
    policy, eval_params = policy_from_run("runs/cpu")      # for agents.evaluation.evaluate

A run directory holds:
  config.json            the resolved TrainConfig (the run's identity; resuming reads it)
  environment.jsonl      one line per start and resume: the env step it began at, the time, and the code,
                         packages, CPU and XLA devices it ran on (`agents.provenance`; the same seed gives
                         the same run only on the same of these)
  metrics.jsonl          one line per chunk: env_steps, updates, steps/s, training-episode stats
  eval.jsonl             one line per validation: Table-1 rows after 50 steps, at step 350 and at the end
  training_curve.png     training-episode metric, loss; validation litter vs env steps and training minutes
  checkpoints/ckpt-*/    the whole TrainState (params, target, Adam, replay, env states, key)
  policy/ckpt-*/         the policy's network variables only, for `policy_from_run`: the online ones, or
                         their moving average with `optimiser.policy_ema` (`learner.policy_variables`)

Resuming restores the state of the last checkpoint (if it is damaged, the
older intact one kept beside it, with a warning) and truncates the metric
files to what they were at that checkpoint, so the resumed run continues
exactly as an uninterrupted one; if no checkpoint is intact, `train` raises
`CheckpointError` before touching any file of the run. metrics.jsonl is strict
JSON: `null` where a chunk ended no episode (NaN) or made no update. Training maps (mapping env): the training
split of the shipped real maps; validation: the 40 held-out maps with the
protocol of `agents.evaluation` (centre start, collisions forbidden,
oscillation breaker). The coverage gridworld trains without validation.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from agents.checkpoint import CheckpointError, load_latest, save_checkpoint
from agents.config import TrainConfig
from agents.envs import make_env
from agents.devices import replicated_value
from agents.learner import make_train, policy_variables, summarize_chunk
from agents.networks import QNetwork, make_network
from agents.provenance import differences, environment

CONFIG_FILE = "config.json"
POLICY_DIR = "policy"  # the policy's variables of the latest checkpoint (`learner.policy_variables`; small)
CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"
EVAL_FILE = "eval.jsonl"
FINAL_EVAL_FILE = "final_eval.json"  # written when a run ends: it is finished (`agents.runner.finished`)
ENVIRONMENT_FILE = "environment.jsonl"
PLOT_FILE = "training_curve.png"

Variables = dict[str, Any]


class GreedyQ:
    """apply_fn(variables, obs (M, *obs_shape)) -> q (M, A) with the noise off (mean weights).

    One object per network, reused, so `agents.policies.q_policy` jits once.
    """

    def __init__(self, network: QNetwork) -> None:
        self.network = network

    def __call__(self, variables: Variables, obs: jax.Array) -> jax.Array:
        return self.network.apply(variables, obs, noise_key=None).q_values


def greedy_q(config: TrainConfig, network: QNetwork, mirror: bool | None = None):
    """The greedy policy's apply_fn of a run: `GreedyQ`, averaged over the env's mirrors (`agents.symmetry.MirroredQ`)
    if `mirror` says so; None = as the run's `network.mirror_acting` says."""
    from agents.symmetry import MirroredQ

    mirror = config.network.mirror_acting if mirror is None else mirror
    return MirroredQ(GreedyQ(network), config.env.params().action_set) if mirror else GreedyQ(network)


def training_maps(config: TrainConfig):
    """(train bank, validation bank) of the mapping env: the shipped split, plus `env.generated_maps` maps
    of the learned generator in the train bank (`mapping_jax.maps.mixed_split`); (None, None) for the gridworld."""
    if config.env.kind != "mapping":
        return None, None
    from mapping_jax.maps import mixed_split

    return mixed_split(config.env.params(), config.env.generated_maps)


def validation_maps(config: TrainConfig):
    """The validation bank of the mapping env, the 40 held-out shipped maps (`training_maps`'s second
    bank, without generating `env.generated_maps` training maps first); None for the gridworld."""
    if config.env.kind != "mapping":
        return None
    from mapping_jax.maps import shipped_split

    return shipped_split(config.env.params())[1]


def load_config(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a training run: no {CONFIG_FILE}")
    try:
        return TrainConfig.from_json(path.read_text())
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def load_run(run_dir) -> tuple[TrainConfig, QNetwork, Variables]:
    """(config, network, policy variables) of the latest intact policy saved in a run directory.

    A damaged latest policy checkpoint falls back to an older intact one with a
    warning (`agents.checkpoint.load_latest`); FileNotFoundError if there is none.
    """
    run_dir = Path(run_dir)
    config = load_config(run_dir)
    env = make_env(config.env, maps=shape_only_maps(config))
    network = make_network(config.network, env.num_actions, config.env.network_env_params())
    obs = jnp.zeros((1,) + tuple(env.obs_shape), jnp.float32)
    template = dict(jax.eval_shape(network.init, jax.random.PRNGKey(0), obs))
    try:
        variables, _, _ = load_latest(run_dir / POLICY_DIR, template)
    except CheckpointError as error:
        raise FileNotFoundError(f"{run_dir} has no intact saved policy ({error})") from None
    return config, network, jax.tree.map(jnp.asarray, variables)


def shape_only_maps(config: TrainConfig):
    """A one-map bank of the run's grid (the network's shapes do not depend on the maps)."""
    if config.env.kind != "mapping":
        return None
    from mapping_jax.maps import MapBank

    x, y, _ = config.env.params().grid_shape
    return MapBank(jnp.full((1, x, y), config.env.params().height_range[0], jnp.int32), augment=False)


def policy_from_run(run_dir, name: str | None = None, mirror: bool | None = None):
    """(Policy, EnvParams): the greedy (noise-off) Q-policy of a mapping run, for `agents.evaluation`;
    `mirror` as for `greedy_q`.

    The Policy masks illegal actions (collision-free evaluation); the
    oscillation breaker is added by `experiments.evaluate.load_agent`.
    EnvParams is the run's *evaluation* env (centre start, collisions forbidden).
    """
    from agents.policies import q_policy

    config, network, variables = load_run(run_dir)
    if config.env.kind != "mapping":
        raise ValueError(f"{run_dir} trained on the {config.env.kind} env; only mapping runs are evaluated here")
    from agents.symmetry import MirroredQ

    apply_fn = greedy_q(config, network, mirror)
    name = (name or Path(run_dir).name) + ("+mirror" if isinstance(apply_fn, MirroredQ) else "")
    policy = q_policy(apply_fn, variables, name=name)
    return policy, config.env.eval_params()


# ---------------------------------------------------------------------------
# The training loop
# ---------------------------------------------------------------------------


def _truncate_lines(path: Path, n_lines: int) -> None:
    if path.exists():
        path.write_text("".join(path.read_text().splitlines(keepends=True)[:n_lines]))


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


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def plot_run(run_dir: Path, episode_metric: str) -> None:
    from agents.plots import plot_training_curve

    plot_training_curve(_read_jsonl(run_dir / METRICS_FILE), _read_jsonl(run_dir / EVAL_FILE),
                        run_dir / PLOT_FILE, episode_metric)


def train(config: TrainConfig, out: Path, resuming: bool, minutes: float | None = None,
          progress: bool = True, evaluate: bool = True) -> dict[str, Any]:
    """Run (or continue) training into `out`; returns the last chunk's metrics record."""
    from tqdm.auto import tqdm

    from agents.evaluation import validate

    schedule = config.schedule
    train_maps, val_maps = training_maps(config)
    fns = make_train(config, make_env(config.env, train_maps))
    apply_fn = greedy_q(config, fns.network)
    evaluate = evaluate and val_maps is not None
    episode_metric = fns.env.episode_metrics[0]

    # With several processes (jax.distributed) all of them train; the first alone writes files and validates.
    writer = jax.process_index() == 0
    key = jax.random.PRNGKey(config.seed)
    if resuming:  # the state's structure is enough to load into (no need to build a fresh one)
        host_state, meta, path = load_latest(out / CHECKPOINT_DIR, jax.eval_shape(fns.init, key))
        state = fns.put(host_state)
        if writer:
            _truncate_lines(out / METRICS_FILE, meta["metrics_lines"])
            _truncate_lines(out / EVAL_FILE, meta["eval_lines"])
        print(f"resumed from {path} at env step {meta['env_steps']}", flush=True)
    else:
        state = fns.init(key)
        if writer:
            out.mkdir(parents=True, exist_ok=True)
            for name in (METRICS_FILE, EVAL_FILE, ENVIRONMENT_FILE):
                (out / name).unlink(missing_ok=True)
    if writer:  # only now: a failed resume leaves every file as it was
        (out / CONFIG_FILE).write_text(config.to_json())
        here = environment()
        earlier = _read_jsonl(out / ENVIRONMENT_FILE)
        changed = differences(earlier[0], here) if earlier else []
        if changed:
            print(f"warning: resumed on other software or hardware than the run started on ({'; '.join(changed)}): "
                  "it may not continue exactly as a straight run would", flush=True)
        _append_json(out / ENVIRONMENT_FILE, dict(env_steps=int(replicated_value(state.env_steps)),
                                                  started=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **here))

    def checkpoint(state) -> None:
        host = fns.get(state)  # every process takes part in gathering the state
        if not writer:
            return
        iteration = int(host.iteration)
        meta = dict(iteration=iteration, env_steps=int(host.env_steps),
                    metrics_lines=_count_lines(out / METRICS_FILE), eval_lines=_count_lines(out / EVAL_FILE))
        save_checkpoint(out / CHECKPOINT_DIR, host, meta, tag=iteration, keep=schedule.keep_checkpoints)
        save_checkpoint(out / POLICY_DIR, policy_variables(host), meta, tag=iteration, keep=1)
        plot_run(out, episode_metric)

    def validation(env_steps: int) -> dict[str, Any]:
        t_eval = time.time()
        result = validate(config, apply_fn, jax.tree.map(replicated_value, policy_variables(state)), val_maps)
        return dict(env_steps=env_steps, seconds=time.time() - t_eval, **result)

    def time_is_up() -> bool:  # the first process's clock decides for all
        late = deadline is not None and time.time() > deadline
        if jax.process_count() == 1:
            return late
        from jax.experimental import multihost_utils

        return bool(multihost_utils.broadcast_one_to_all(np.bool_(late)))

    env_steps = int(replicated_value(state.env_steps))
    chunks_done = env_steps // schedule.env_steps_per_chunk
    deadline = None if minutes is None else time.time() + 60.0 * minutes
    record: dict[str, Any] = {}
    bar = tqdm(total=schedule.num_chunks * schedule.env_steps_per_chunk, initial=env_steps, unit="step",
               disable=not (progress and writer), dynamic_ncols=True, desc=config.name)
    last_saved = chunks_done if resuming else -1  # the chunk count at the last checkpoint (-1: none yet)
    every = schedule.eval_every_env_steps
    last_value = "-"  # the episode metric of the last chunk in which episodes ended (most chunks end none)
    try:
        while chunks_done < schedule.num_chunks:
            if time_is_up():
                bar.write(f"time budget of {minutes} min reached")
                break
            t0 = time.time()
            state, metrics = fns.chunk(state)
            summary = summarize_chunk(fns.get(metrics), fns.env.episode_metrics)
            elapsed = time.time() - t0
            chunks_done += 1
            env_steps = chunks_done * schedule.env_steps_per_chunk
            record = dict(env_steps=env_steps, updates=int(replicated_value(state.updates)), chunk_seconds=elapsed,
                          env_steps_per_s=schedule.env_steps_per_chunk / elapsed,
                          updates_per_s=summary["updates_in_chunk"] / elapsed, **summary)
            if writer:
                _append_json(out / METRICS_FILE, record)
            bar.update(schedule.env_steps_per_chunk)
            if math.isfinite(summary[episode_metric]):
                last_value = f"{summary[episode_metric]:.2f}"
            bar.set_postfix(sps=f"{record['env_steps_per_s']:.0f}", ups=f"{record['updates_per_s']:.1f}",
                            **{episode_metric: last_value}, eps=f"{summary['epsilon']:.2f}",
                            loss=f"{summary['loss']:.3f}")
            previous = env_steps - schedule.env_steps_per_chunk
            if writer and evaluate and every is not None and env_steps // every > previous // every:
                result = validation(env_steps)
                _append_json(out / EVAL_FILE, result)
                bar.write(f"[eval @ {env_steps}] litter after 50: {result['after_50']['mean']:.1f}, "
                          f"at end: {result['end']['mean']:.1f} ({result['end']['percent']:.0f}%)")
            if schedule.checkpoint_every_chunks and chunks_done % schedule.checkpoint_every_chunks == 0:
                checkpoint(state)
                last_saved = chunks_done
    except KeyboardInterrupt:
        print("interrupted: the state of the last completed chunk is saved", flush=True)
    finally:
        bar.close()
    if chunks_done != last_saved:
        checkpoint(state)
    if writer and chunks_done >= schedule.num_chunks and evaluate:
        final = validation(env_steps)
        (out / FINAL_EVAL_FILE).write_text(json.dumps(final, indent=1))
        print(f"final validation: after 50 steps {final['after_50']['mean']:.1f}, "
              f"at end {final['end']['mean']:.1f} litter", flush=True)
    return record
