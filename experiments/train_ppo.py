"""PPO baseline: rejax's PPO on the large preset for a wall-clock budget, then the evaluation protocol.

    pip install -e ".[ppo]"
    python -m experiments.train_ppo --network mlp --minutes 10 --out runs/ppo_mlp
    python -m experiments.train_ppo --network cnn --minutes 60 --out runs/ppo_cnn

Training: `rejax.PPO` (0.1.3, the five-value gymnax step API) on
`mapping_jax.gymnax_env.UnderwaterMapping(params, train_maps, step_api="five")`
with the actor and critic of `agents.ppo` (MLP or CNN torso); the maps are
the training split of the shipped maps (`shipped_split`), never the 40
held-out ones; collisions forbidden, random start (the preset's). rejax treats
a time-out as terminal (it reads only `done`). Hyperparameters: rejax's
defaults and 64 envs x 64 steps per iteration (`PPO_CONFIG`). The budget
counts compilation; training runs in jitted chunks of `--chunk` env steps and
stops before a chunk that would overrun it (or at `--steps`).

Evaluation (`experiments.evaluate`): the 40 held-out maps, centre start,
collisions forbidden, 400 steps, seed 0; the actor samples among the legal
actions ("ppo") and, as a second row, takes the most probable legal action
with the oscillation breaker ("ppo greedy+breaker", as the protocol runs the
Rainbow agent). Litter found after 50, at 350 and at 400 steps is printed and
written to `<out>/summary.json`, next to `config.json`, `train_log.jsonl`,
the actor's weights (`actor.msgpack`) and the evaluation report (`<out>/eval`).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from flax import serialization

from agents.policies import with_breaker
from agents.ppo import TORSOS, Actor, Critic, actor_policy
from agents.evaluation import evaluate
from agents.reports import write_report
from mapping_jax.gymnax_env import UnderwaterMapping
from mapping_jax.maps import shipped_split
from mapping_jax.types import EnvParams

PPO_CONFIG = dict(num_envs=64, num_steps=64, num_epochs=8, num_minibatches=16, learning_rate=3e-4,
                  gamma=0.99, gae_lambda=0.95, clip_eps=0.2, vf_coef=0.5, ent_coef=0.01)
REPORT_STEPS = (50, 350, 400)


def _no_evaluation(algo, ts, rng) -> jax.Array:
    """rejax's periodic evaluation, switched off (the protocol runs once, at the end)."""
    return jnp.zeros(())


def make_ppo(env: UnderwaterMapping, network: str, chunk: int, **overrides: Any):
    """A `rejax.PPO` on `env` whose `train(train_state=ts)` runs `chunk` env steps. Returns (algo, actor)."""
    from rejax import PPO

    if network not in TORSOS:
        raise ValueError(f"network must be one of {TORSOS}, got {network!r}")
    config = {**PPO_CONFIG, **overrides}
    per_iteration = config["num_envs"] * config["num_steps"]
    if chunk < per_iteration or chunk % per_iteration:
        raise ValueError(f"chunk={chunk} must be a positive multiple of num_envs * num_steps = {per_iteration}")
    algo = PPO.create(env=env, env_params=env.default_params, total_timesteps=chunk, eval_freq=chunk,
                      skip_initial_evaluation=True, **config)
    actor = Actor(env.num_actions, network)
    return algo.replace(actor=actor, critic=Critic(network), eval_callback=_no_evaluation), actor


def train(algo, key: jax.Array, minutes: float, max_steps: int | None = None, log=functools.partial(print, flush=True)):
    """Train in chunks until the budget (wall clock, compilation included) or `max_steps` is reached.

    Returns the final rejax train state and the log records ({steps, seconds}).
    """
    start = time.perf_counter()
    budget = 60.0 * minutes
    run_chunk = jax.jit(lambda ts: algo.train(train_state=ts)[0])
    ts = jax.jit(algo.init_state)(key)
    records, last = [], 0.0
    while True:
        steps = int(ts.global_step)
        elapsed = time.perf_counter() - start
        if (max_steps is not None and steps >= max_steps) or (records and elapsed + last > budget):
            break
        t0 = time.perf_counter()
        ts = jax.block_until_ready(run_chunk(ts))
        last = time.perf_counter() - t0
        records.append({"steps": int(ts.global_step), "seconds": round(time.perf_counter() - start, 2)})
        log(f"{records[-1]['steps']:>10d} env steps  {records[-1]['seconds']:8.1f} s  "
            f"({algo.total_timesteps / last:,.0f} steps/s this chunk)")
    return ts, records


def evaluate_actor(actor: Actor, actor_params: Any, params: EnvParams, maps, episodes: int = 40, seed: int = 0):
    """The protocol's Results of the sampling actor and of the greedy actor with the breaker."""
    sampled = actor_policy(actor, actor_params, greedy=False, name="ppo")
    greedy = with_breaker(actor_policy(actor, actor_params, greedy=True, name="ppo greedy"))
    return [evaluate(p, params, maps, episodes, max(REPORT_STEPS), seed) for p in (sampled, greedy)]


def summary_rows(results) -> dict[str, dict[str, float]]:
    """{agent: {"after_50": mean, "at_350": mean, "at_400": mean}} of litter found."""
    names = {50: "after_50", 350: "at_350", 400: "at_400"}
    return {r.name: {names[s]: round(r.row(s)["mean"], 2) for s in REPORT_STEPS} for r in results}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.train_ppo", description=__doc__.split("\n")[0])
    parser.add_argument("--network", choices=TORSOS, default="mlp")
    parser.add_argument("--minutes", type=float, required=True, help="wall-clock training budget, compilation included")
    parser.add_argument("--steps", type=int, default=None, help="stop earlier at this many env steps")
    parser.add_argument("--chunk", type=int, default=16_384, help="env steps per jitted training call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    return parser


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    params = EnvParams.large()
    train_maps, val_maps = shipped_split(params)
    env = UnderwaterMapping(params, train_maps, step_api="five")
    algo, actor = make_ppo(env, args.network, args.chunk)
    args.out.mkdir(parents=True, exist_ok=True)
    config = {"network": args.network, "preset": "large", "minutes": args.minutes, "seed": args.seed,
              "chunk": args.chunk, "ppo": PPO_CONFIG, "train_maps": int(train_maps.size), "library": "rejax"}
    (args.out / "config.json").write_text(json.dumps(config, indent=2))
    ts, records = train(algo, jax.random.key(args.seed), args.minutes, args.steps)
    (args.out / "train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    actor_params = ts.actor_ts.params
    (args.out / "actor.msgpack").write_bytes(serialization.to_bytes(actor_params))

    results = evaluate_actor(actor, actor_params, params, val_maps, seed=0)
    write_report(results, args.out / "eval", {**config, "maps": "validation", "steps": max(REPORT_STEPS)})
    summary = {"env_steps": records[-1]["steps"], "train_seconds": records[-1]["seconds"],
               "litter": summary_rows(results)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"PPO ({args.network}), {summary['env_steps']:,} env steps in {summary['train_seconds']:.0f} s; "
          f"litter found on the 40 held-out maps (of {params.litter_count}):")
    for name, row in summary["litter"].items():
        print(f"  {name:<20} after 50: {row['after_50']:5.1f}   at 350: {row['at_350']:5.1f}   at 400: {row['at_400']:5.1f}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
