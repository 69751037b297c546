"""Throughput of the whole training loop (act + env + store + PER + learn), per network.

    python -m experiments.bench_train                      # cpu preset, shallow and deep torsos
    python -m experiments.bench_train --set num_envs=64 --set env_steps_per_update=8 --blocks 40

For each torso it builds `make_train` on the training maps, runs the
warm-up (acting only) and learning blocks once to compile, then times
`--blocks` learning blocks and `--blocks` acting-only blocks, and prints env
steps/s and gradient updates/s. The env-only rate (random actions, batched
`step_auto_reset` in a `lax.scan`, no network) is printed beside it. Times
are wall clock on whatever else the machine is doing: compare rows of one run.
"""

from __future__ import annotations

import argparse
import time

import jax

from agents.overrides import apply_overrides
from agents.envs import make_env
from agents.learner import make_train
from agents.presets import get_config
from agents.replay import bytes_per_transition
from agents.runs import training_maps
from mapping_jax.env import reset, step_auto_reset


def env_only_rate(params, maps, num_envs: int, steps: int = 200) -> float:
    """Env steps/s of the simulator alone (random actions, auto-reset, obs built)."""
    _, state = jax.vmap(lambda k: reset(k, params, maps))(jax.random.split(jax.random.PRNGKey(0), num_envs))

    def body(state, key):
        key_action, key_step = jax.random.split(key)
        action = jax.random.randint(key_action, (num_envs,), 0, params.n_actions)
        obs, state, reward, *_ = jax.vmap(lambda k, s, a: step_auto_reset(k, s, a, params, maps))(
            jax.random.split(key_step, num_envs), state, action)
        return state, reward.sum() + obs[:, 0, 0, 0].sum()

    run = jax.jit(lambda s, keys: jax.lax.scan(body, s, keys))
    keys = jax.random.split(jax.random.PRNGKey(1), steps)
    jax.block_until_ready(run(state, keys))
    t0 = time.perf_counter()
    jax.block_until_ready(run(state, keys))
    return steps * num_envs / (time.perf_counter() - t0)


def time_blocks(fn, state, n: int):
    state, info = fn(state)  # compile (first call)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(n):
        state, info = fn(state)
    jax.block_until_ready(state)
    return state, time.perf_counter() - t0


def bench(config, maps, blocks: int) -> dict[str, float]:
    fns = make_train(config, make_env(config.env, maps))
    state = fns.init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    state, _ = fns.act_block(state)
    state, _ = fns.train_block(state)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    steps_per_block = config.schedule.num_envs * config.schedule.iterations_per_update
    state, act_s = time_blocks(fns.act_block, state, blocks)
    state, train_s = time_blocks(fns.train_block, state, blocks)
    return dict(
        compile_s=compile_s,
        act_steps_per_s=blocks * steps_per_block / act_s,
        train_steps_per_s=blocks * steps_per_block / train_s,
        updates_per_s=blocks * config.schedule.updates_per_iteration / train_s,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--blocks", type=int, default=20, help="timed blocks per measurement")
    parser.add_argument("--torsos", nargs="+", default=["shallow", "deep"])
    args = parser.parse_args(argv)

    base = apply_overrides(get_config(args.config), args.set)
    num_envs = base.schedule.num_envs
    base = apply_overrides(base, [f"buffer_size={min(base.replay.buffer_size, 64 * num_envs * 8)}",
                                  f"learning_starts={base.replay.batch_size}"])
    maps, _ = training_maps(base)
    env_rate = env_only_rate(base.env.params(), maps, num_envs)
    print(f"config {base.name}: {num_envs} envs, batch {base.replay.batch_size}, "
          f"1 update per {base.schedule.env_steps_per_update} env steps, n-step {base.replay.n_step}; "
          f"{bytes_per_transition(base, make_env(base.env, maps))} bytes per stored transition; devices: {jax.devices()}")
    header = f"{'torso':8} {'env-only steps/s':>17} {'acting steps/s':>15} {'training steps/s':>17} {'updates/s':>10} {'compile s':>10}"
    print(header)
    print("-" * len(header))
    for torso in args.torsos:
        result = bench(apply_overrides(base, [f"torso={torso}"]), maps, args.blocks)
        print(f"{torso:8} {env_rate:17.0f} {result['act_steps_per_s']:15.0f} {result['train_steps_per_s']:17.0f} "
              f"{result['updates_per_s']:10.1f} {result['compile_s']:10.0f}", flush=True)


if __name__ == "__main__":
    main()
