"""Throughput of the whole training loop (act + env + store + PER + learn): where the time goes, on 1 and all devices.

    python -m experiments.bench_train --config cpu_value --torsos shallow     # devices 1 and all cores
    python -m experiments.bench_train --devices 1 2 --blocks 10 --set num_envs=64
    python -m experiments.bench_train --cpu-settings --config cpu_value --torsos shallow

For each torso and device count it builds `make_train` on the training maps
(`schedule.devices`: data parallel, `agents.learner`) and compiles; then, in
each of `--rounds` rounds, every row in turn times `--blocks` acting-only
blocks and `--blocks` learning blocks: env steps/s and gradient updates/s
(medians over the rounds), one row per device count, in one process. The
rows taking turns puts a drift in the machine's speed into every row alike
rather than into their ratios (timed one after the other, two identical
acting rows once differed by 1.36x). The second table (one device) splits one
update's time into its parts, each jitted and timed alone: an iteration of acting (network,
env step, store), the env step alone (random actions, no network), sampling
a PER batch, the three forward passes of the loss, the gradient step
(forward, backward, Adam) and the rest of the block (priority update, target
copy, dispatch). The gradient step's FLOP count comes from XLA's cost
analysis; beside its FLOP/s stands the dense-matmul FLOP/s measured in the
same run. A config with mirrored replay (`replay.mirror`, e.g. `cpu_mirror`) gets each
row twice, with the mirrors on and off, so their cost is a ratio measured in
one run. `--scan` adds the env steps/s of one whole chunk run as the host
loop over blocks and as one lax.scan (`make_train(scan=...)`): the learner
uses the scan on accelerators, the loop on the CPU.

`--cpu-settings` runs the first table once per XLA CPU setting, each in its
own process (XLA reads its flags when it starts): one device using XLA's
intra-op threads, one single-threaded device, one device per core with and
without intra-op threads. Times are wall clock on whatever else the machine
is doing: compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp

from agents.envs import make_env
from agents.learner import make_optimizer, make_train
from agents.overrides import apply_overrides
from agents.presets import get_config
from agents.replay import bytes_per_transition
from agents.runs import training_maps
from mapping_jax.env import reset, step_auto_reset
from mapping_jax.parallel import ask_cpu_devices

ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
CORES = os.cpu_count() or 1
# name -> (devices, XLA_FLAGS) of `--cpu-settings`
CPU_SETTINGS = {
    "1 device, intra-op threads": (1, ""),
    "1 device, 1 thread": (1, ONE_THREAD),
    f"{CORES} devices, intra-op threads": (CORES, ""),
    f"{CORES} devices, 1 thread each": (CORES, ONE_THREAD),
}


def seconds_per_call(fn, *args, n: int = 20) -> float:
    """Wall-clock seconds of one call of jitted `fn(*args)` (compiled first; the result is discarded)."""
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(n):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / n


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
    return steps * num_envs / seconds_per_call(run, state, jax.random.split(jax.random.PRNGKey(1), steps), n=1)


def time_blocks(fn, state, n: int):
    state, info = fn(state)  # compile (first call)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(n):
        state, info = fn(state)
    jax.block_until_ready(state)
    return state, time.perf_counter() - t0


def interleaved_seconds(runs: list[tuple[object, object]], blocks: int, rounds: int, clock=time.perf_counter):
    """Seconds per block of each run's `act_block` and `train_block`, its rounds taking turns with the others'.

    `runs`: (TrainFns, state) pairs, compiled. Each of `rounds` rounds times `blocks` act blocks, then `blocks` train
    blocks, of every run in turn; a run's figure is the median over rounds. A drift in the machine's speed (another
    process, the clock) then falls on every run alike, where timing one run after the other would put it into their
    ratio. Returns (the runs' last states, [(act seconds, train seconds) per block for each run]).
    """
    states = [state for _, state in runs]
    times = [([], []) for _ in runs]
    for _ in range(rounds):
        for i, (fns, _) in enumerate(runs):
            for fn, out in ((fns.act_block, times[i][0]), (fns.train_block, times[i][1])):
                t0 = clock()
                for _ in range(blocks):
                    states[i], _ = fn(states[i])
                jax.block_until_ready(states[i])
                out.append((clock() - t0) / blocks)
    return states, [(statistics.median(act), statistics.median(train)) for act, train in times]


def matmul_flops_per_s(n: int = 1024) -> float:
    """Measured float32 dense-matmul FLOP/s (2 n^3 per product) on the default device."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    return 2 * n**3 / seconds_per_call(jax.jit(lambda x: x @ x), a, n=10)


def prepare(config, maps):
    """`make_train`'s functions for `config` on `maps`, compiled, and a state that has acted and learned once:
    (TrainFns, state, compile seconds)."""
    fns = make_train(config, make_env(config.env, maps), scan=False)
    state = fns.init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    state, _ = fns.act_block(state)
    state, _ = fns.train_block(state)
    jax.block_until_ready(state)
    return fns, state, time.perf_counter() - t0


def rates_of(config, act_s: float, train_s: float) -> dict[str, float]:
    """Env steps/s and updates/s from the seconds per acting block and per learning block."""
    steps_per_block = config.schedule.num_envs * config.schedule.iterations_per_update
    return dict(act_steps_per_s=steps_per_block / act_s, train_steps_per_s=steps_per_block / train_s,
                updates_per_s=config.schedule.updates_per_iteration / train_s)


def chunk_rates(config, maps, fns, state) -> dict[str, float]:
    """Env steps/s of one whole chunk run as the host loop over blocks and as one lax.scan (`make_train(scan=True)`)."""
    chunk_steps = config.schedule.env_steps_per_chunk
    state, loop_s = time_blocks(fns.chunk, state, 1)
    _, scan_s = time_blocks(make_train(config, make_env(config.env, maps), scan=True).chunk, state, 1)
    return dict(loop_chunk_steps_per_s=chunk_steps / loop_s, scan_chunk_steps_per_s=chunk_steps / scan_s)


def breakdown(config, fns, state, rates: dict[str, float], env_rate: float) -> dict[str, float]:
    """Milliseconds per gradient update in each part of a learning block, and the gradient step's FLOP/s."""
    schedule = config.schedule
    iterations_per_update = schedule.iterations_per_update / schedule.updates_per_iteration
    act_ms = 1e3 * schedule.num_envs / rates["act_steps_per_s"] * iterations_per_update
    key = jax.random.PRNGKey(1)
    batch = fns.sample(key, state.replay, jnp.float32(0.5))
    learner = (state.variables, state.target_variables, state.opt_state, state.updates)
    sample_ms = 1e3 * seconds_per_call(fns.sample, key, state.replay, jnp.float32(0.5))
    step_ms = 1e3 * seconds_per_call(fns.gradient_step, *learner, batch, key)
    forward = jax.jit(lambda v, b: (fns.greedy_q(v, b.obs), fns.greedy_q(v, b.next_obs), fns.greedy_q(v, b.next_obs)))
    forward_ms = 1e3 * seconds_per_call(forward, state.variables, batch)
    optimizer = make_optimizer(config.optimiser, schedule.total_updates)
    params = state.variables["params"]
    adam = jax.jit(lambda g, s, p: optimizer.update(g, s, p))
    adam_ms = 1e3 * seconds_per_call(adam, params, state.opt_state, params)
    update_ms = 1e3 / rates["updates_per_s"]
    cost = fns.gradient_step.lower(*learner, batch, key).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan"))) * schedule.devices  # the analysis is of one device's program
    return dict(
        update_ms=update_ms,
        acting_ms=act_ms,
        env_ms=1e3 * schedule.num_envs / env_rate * iterations_per_update,
        sample_ms=sample_ms,
        forward_ms=forward_ms,
        backward_ms=step_ms - forward_ms - adam_ms,
        adam_ms=adam_ms,
        rest_ms=update_ms - act_ms - sample_ms - step_ms,
        gflops_per_update=flops / 1e9,
        gflop_per_s=flops / step_ms * 1e3 / 1e9,
    )


def print_tables(base, maps, torsos: list[str], device_counts: list[int], blocks: int, rounds: int, parts: bool,
                 scan: bool = False) -> list[dict]:
    num_envs = base.schedule.num_envs
    env_rate = env_only_rate(base.env.params(), maps, num_envs)
    matmul = matmul_flops_per_s()
    print(f"config {base.name}: {num_envs} envs, batch {base.replay.batch_size}, "
          f"1 update per {base.schedule.env_steps_per_update} env steps, n-step {base.replay.n_step}; "
          f"{bytes_per_transition(base, make_env(base.env, maps))} bytes per stored transition; "
          f"{jax.device_count()} {jax.devices()[0].platform} device(s); XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    header = (f"{'torso':8} {'devices':>7} {'mirror':>6} {'env-only steps/s':>17} {'acting steps/s':>15} {'training steps/s':>17} "
              f"{'updates/s':>10} {'compile s':>10}" + (f" {'chunk: loop':>12} {'scan':>7}" if scan else ""))
    print(header + "\n" + "-" * len(header))
    # A config with mirrored replay is timed without the mirrors too: their cost, measured under the same load.
    mirrors = [True, False] if base.replay.mirror else [False]
    configs = [apply_overrides(base, [f"torso={torso}", f"schedule.devices={devices}",
                                      f"replay.mirror={str(mirror).lower()}"])
               for torso in torsos for devices in device_counts for mirror in mirrors]
    prepared = [prepare(config, maps) for config in configs]
    states, seconds = interleaved_seconds([(fns, state) for fns, state, _ in prepared], blocks, rounds)
    rows = []
    for config, (fns, _, compile_s), state, (act_s, train_s) in zip(configs, prepared, states, seconds):
        rates = dict(compile_s=compile_s, **rates_of(config, act_s, train_s))
        if scan:
            rates |= chunk_rates(config, maps, fns, state)
        torso, devices, mirror = config.network.torso, config.schedule.devices, config.replay.mirror
        chunks = f" {rates['loop_chunk_steps_per_s']:12.0f} {rates['scan_chunk_steps_per_s']:7.0f}" if scan else ""
        print(f"{torso:8} {devices:7d} {'on' if mirror else 'off':>6} {env_rate:17.0f} "
              f"{rates['act_steps_per_s']:15.0f} {rates['train_steps_per_s']:17.0f} {rates['updates_per_s']:10.1f} "
              f"{rates['compile_s']:10.0f}" + chunks, flush=True)
        row = dict(torso=torso, devices=devices, mirror=mirror, env_only_steps_per_s=env_rate, **rates)
        if parts and devices == 1:
            row |= breakdown(config, fns, state, rates, env_rate)
        rows.append(row)
    if parts:
        names = ["update_ms", "acting_ms", "env_ms", "sample_ms", "forward_ms", "backward_ms", "adam_ms", "rest_ms"]
        print(f"\nms per gradient update (acting: the update's share of iterations; env: its part of acting; "
              f"backward: gradient step - forward - Adam); matmul {matmul / 1e9:.1f} GFLOP/s")
        header = f"{'torso':8} {'devices':>7} {'mirror':>6} " + " ".join(f"{n[:-3]:>9}" for n in names) + f" {'GFLOP':>6} {'GFLOP/s':>8} {'of matmul':>9}"
        print(header + "\n" + "-" * len(header))
        for row in (row for row in rows if "update_ms" in row):
            print(f"{row['torso']:8} {row['devices']:7d} {'on' if row['mirror'] else 'off':>6} " + " ".join(f"{row[n]:9.1f}" for n in names)
                  + f" {row['gflops_per_update']:6.2f} {row['gflop_per_s']:8.1f} {row['gflop_per_s'] * 1e9 / matmul:9.0%}")
    return rows


def compare_cpu_settings(argv: list[str]) -> None:
    """The first table once per `CPU_SETTINGS`, each setting in a fresh process; then one line per setting."""
    summary = []
    for name, (devices, flags) in CPU_SETTINGS.items():
        print(f"\n=== {name} ===", flush=True)
        env = dict(os.environ, XLA_FLAGS=flags)
        out = subprocess.run([sys.executable, "-m", "experiments.bench_train", *argv, "--devices", str(devices),
                              "--no-breakdown", "--json"], env=env, capture_output=True, text=True)
        print(out.stdout.split("@@json")[0], end="")
        if out.returncode != 0:
            print(out.stderr[-2000:])
            continue
        summary += [dict(setting=name, **row) for row in json.loads(out.stdout.split("@@json")[1])]
    print(f"\n{'setting':32} {'torso':8} {'mirror':>6} {'updates/s':>10} {'training steps/s':>17} {'acting steps/s':>15}")
    for row in summary:
        print(f"{row['setting']:32} {row['torso']:8} {'on' if row['mirror'] else 'off':>6} {row['updates_per_s']:10.1f} {row['train_steps_per_s']:17.0f} "
              f"{row['act_steps_per_s']:15.0f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--blocks", type=int, default=5, help="timed blocks per round and measurement")
    parser.add_argument("--rounds", type=int, default=4, help="rounds of every row's blocks in turn (medians)")
    parser.add_argument("--torsos", nargs="+", default=["shallow", "deep"])
    parser.add_argument("--devices", type=int, nargs="+", help=f"device counts to compare (default: 1 and {CORES})")
    parser.add_argument("--no-breakdown", action="store_true", help="only the first table")
    parser.add_argument("--scan", action="store_true", help="also time whole chunks: host loop vs one lax.scan")
    parser.add_argument("--cpu-settings", action="store_true", help="compare XLA CPU settings, one process each")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # rows after '@@json' (--cpu-settings)
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    if args.cpu_settings:
        return compare_cpu_settings([a for a in argv if a != "--cpu-settings"])
    device_counts = args.devices or sorted({1, CORES})
    ask_cpu_devices(max(device_counts))  # before JAX's first computation
    if max(device_counts) > jax.device_count():
        parser.error(f"--devices {max(device_counts)}: JAX sees {jax.device_count()} device(s)")

    base = apply_overrides(get_config(args.config), args.set)
    num_envs = base.schedule.num_envs
    base = apply_overrides(base, [f"buffer_size={min(base.replay.buffer_size, 64 * num_envs * 8)}",
                                  f"learning_starts={base.replay.batch_size}"])
    maps, _ = training_maps(base)
    rows = print_tables(base, maps, args.torsos, device_counts, args.blocks, args.rounds, parts=not args.no_breakdown,
                        scan=args.scan)
    if args.json:
        print("@@json" + json.dumps(rows))


if __name__ == "__main__":
    main()
