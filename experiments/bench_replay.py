"""Benchmark replay memories and Q-networks on one CPU core; prints a table.

Rows:
  * sum-tree PER: one step = sample 32 + update 32 priorities + insert B
    items, at several capacities (tiny item, buffer filled first), timed
    inside a jitted lax.scan as the trainer would run it;
  * rank-based PER: the same step, and one full re-rank (argsort);
  * shallow vs deep Rainbow net: greedy noisy acting (obs/s, batch 64) and
    full double-Q C51 updates (updates/s, batch 32, Adam, online net at s and
    s', target net at s'), as one jitted call per update and inside a jitted
    lax.scan (on XLA:CPU conv training inside a while loop runs ~4x slower
    than the same update as its own call or fully unrolled).

Timings are the best of `--repeats` blocks (other processes share the
machine). Usage: python -m experiments.bench_replay [--quick] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import time


def _pin_to_cores(threads: int) -> None:
    """Restrict this process (and XLA's thread pool) to `threads` cores; call before importing jax."""
    cores = sorted(os.sched_getaffinity(0))[:threads]
    os.sched_setaffinity(0, set(cores))
    flags = os.environ.get("XLA_FLAGS", "")
    if threads == 1:
        flags += " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    os.environ["XLA_FLAGS"] = flags.strip()


def _best_time(fn, repeats: int) -> float:
    """Best wall time (s) of `fn()` over `repeats` runs, after one warm-up run."""
    import jax

    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return best


def bench_sum_tree(capacity: int, insert_batch: int, steps: int, repeats: int, item) -> float:
    """Seconds per (sample 32 + update 32 + insert `insert_batch`) step."""
    import jax
    import jax.numpy as jnp

    from agents import replay as rp

    batch = jax.tree.map(lambda x: jnp.zeros((insert_batch,) + x.shape, x.dtype), item)

    @jax.jit
    def fill(state):
        # Fill to capacity quickly with a few big inserts, then random priorities.
        chunk = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), item)
        state = rp.per_add(state, chunk)
        prios = jax.random.uniform(jax.random.PRNGKey(0), (capacity,))
        return rp.per_update(state, jnp.arange(capacity), prios)

    def one_step(state, key):
        sample_key, td_key = jax.random.split(key)
        sample = rp.per_sample(state, sample_key, 32, 0.5)
        state = rp.per_update(state, sample.indices, jax.random.uniform(td_key, (32,)))
        return rp.per_add(state, batch), sample.weights.sum()

    run = jax.jit(lambda state, keys: jax.lax.scan(one_step, state, keys), donate_argnums=0)
    state = fill(rp.per_init(item, capacity))
    keys = jax.random.split(jax.random.PRNGKey(1), steps)

    def block():
        nonlocal state
        state, out = run(state, keys)
        return out

    return _best_time(block, repeats) / steps


def bench_rank(capacity: int, insert_batch: int, steps: int, repeats: int, item) -> tuple[float, float]:
    """(seconds per sample+update+insert step, seconds per full re-rank)."""
    import jax
    import jax.numpy as jnp

    from agents import replay as rp

    batch = jax.tree.map(lambda x: jnp.zeros((insert_batch,) + x.shape, x.dtype), item)

    @jax.jit
    def fill(state):
        chunk = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), item)
        state = rp.rank_add(state, chunk)
        td = jax.random.uniform(jax.random.PRNGKey(0), (capacity,))
        return rp.rank_rerank(rp.rank_update(state, jnp.arange(capacity), td))

    def one_step(state, key):
        sample_key, td_key = jax.random.split(key)
        sample = rp.rank_sample(state, sample_key, 32, 0.5)
        state = rp.rank_update(state, sample.indices, jax.random.uniform(td_key, (32,)))
        return rp.rank_add(state, batch), sample.weights.sum()

    run = jax.jit(lambda state, keys: jax.lax.scan(one_step, state, keys), donate_argnums=0)
    rerank = jax.jit(rp.rank_rerank, donate_argnums=0)
    state = fill(rp.rank_init(item, capacity, alpha=0.7))
    keys = jax.random.split(jax.random.PRNGKey(1), steps)

    def block_steps():
        nonlocal state
        state, out = run(state, keys)
        return out

    def block_rerank():
        nonlocal state
        state = rerank(state)
        return state.slot_by_rank

    return _best_time(block_steps, repeats) / steps, _best_time(block_rerank, max(1, repeats // 2))


def bench_network(torso: str, num_actions: int, obs_shape, repeats: int) -> tuple[float, float, float, int]:
    """(acts/s at batch 64, C51 double-Q updates/s at batch 32 as one jitted call,
    the same inside a jitted lax.scan of 10 updates, parameter count)."""
    import jax
    import jax.numpy as jnp
    import optax

    from agents.losses import categorical_double_q
    from agents.networks import QNetwork, categorical_support

    net = QNetwork(num_actions=num_actions, torso=torso)
    key = jax.random.PRNGKey(0)
    obs = jax.random.uniform(key, (64,) + tuple(obs_shape), minval=-1.0, maxval=1.0)
    variables = jax.jit(net.init)(key, obs[:1])
    support = categorical_support(net.num_atoms, net.v_min, net.v_max)
    optimizer = optax.adam(1e-4)

    @jax.jit
    def act(variables, obs, key):
        return jnp.argmax(net.apply(variables, obs, noise_key=key).q_values, axis=-1)

    def update(carry, key):
        variables, target_params, opt_state = carry
        k_online, k_next, k_target = jax.random.split(key, 3)
        s, s_next = obs[:32], obs[32:]
        a = jnp.zeros((32,), jnp.int32)
        r, discount = jnp.ones((32,)), jnp.full((32,), 0.99**3)

        def loss_fn(params):
            online = {**variables, "params": params}
            out, new_state = net.apply(online, s, noise_key=k_online, update_spectral=True, mutable=["spectral"])
            out_next = net.apply(online, s_next, noise_key=k_next)
            target = net.apply({**variables, "params": target_params}, s_next, noise_key=k_target)
            result = categorical_double_q(out.logits, a, r, discount, target.logits, out_next.q_values, support)
            return jnp.mean(result.loss), new_state

        (loss, new_state), grads = jax.value_and_grad(loss_fn, has_aux=True)(variables["params"])
        updates, opt_state = optimizer.update(grads, opt_state)
        variables = {**variables, **new_state, "params": optax.apply_updates(variables["params"], updates)}
        return (variables, target_params, opt_state), loss

    num_updates = 10
    single_update = jax.jit(update)
    run_updates = jax.jit(lambda carry, keys: jax.lax.scan(update, carry, keys))
    carry = (variables, variables["params"], optimizer.init(variables["params"]))
    keys = jax.random.split(key, num_updates)
    acts_per_s = 64 / _best_time(lambda: act(variables, obs, key), repeats * 10)
    updates_per_s = 1 / _best_time(lambda: single_update(carry, key)[1], repeats * 3)
    scanned_updates_per_s = num_updates / _best_time(lambda: run_updates(carry, keys)[1], repeats)
    params = sum(x.size for x in jax.tree.leaves(variables["params"]))
    return acts_per_s, updates_per_s, scanned_updates_per_s, params


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1, help="CPU cores to use (default 1)")
    parser.add_argument("--insert-batch", type=int, default=16, help="items inserted per step (one per env)")
    parser.add_argument("--steps", type=int, default=200, help="replay steps per timed lax.scan block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks; the best is reported")
    parser.add_argument("--quick", action="store_true", help="skip the 1.5M / 1M capacities")
    parser.add_argument("--preset", choices=("large", "small"), default="large")
    args = parser.parse_args()
    _pin_to_cores(args.threads)

    import jax
    import jax.numpy as jnp

    from agents import replay as rp

    tiny_item = {"id": jax.ShapeDtypeStruct((), jnp.int32)}
    compact_item = {  # what the trainer would store per n-step transition
        "belief": jax.ShapeDtypeStruct((2, 32, 32), jnp.int8),  # s_t and s_{t+n} log-odds
        "pose": jax.ShapeDtypeStruct((2, 4), jnp.int8),  # x, y, z, heading of both states
        "map_id": jax.ShapeDtypeStruct((), jnp.int16),
        "augmentation": jax.ShapeDtypeStruct((), jnp.uint8),
        "action": jax.ShapeDtypeStruct((), jnp.uint8),
        "n_step_return": jax.ShapeDtypeStruct((), jnp.float32),
        "bootstrap_discount": jax.ShapeDtypeStruct((), jnp.float16),
    }
    capacities = [10_000, 100_000] + ([] if args.quick else [1_500_000])
    rank_capacity = 100_000 if args.quick else 1_000_000

    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {args.threads} core(s), insert batch {args.insert_batch}")
    print(f"compact item: {rp.bytes_per_item(compact_item)} B -> 1.5M items = {rp.bytes_per_item(compact_item) * 1.5e6 / 2**30:.2f} GiB")
    print()
    print(f"{'replay step (sample 32 + update 32 + insert B)':<52}{'capacity':>10}{'per step':>12}")
    for capacity in capacities:
        t = bench_sum_tree(capacity, args.insert_batch, args.steps, args.repeats, tiny_item)
        print(f"{'sum-tree PER, tiny item':<52}{capacity:>10,}{t * 1e6:>10.0f}us", flush=True)
    t = bench_sum_tree(100_000, args.insert_batch, args.steps, args.repeats, compact_item)
    print(f"{'sum-tree PER, compact item':<52}{100_000:>10,}{t * 1e6:>10.0f}us", flush=True)
    t_step, t_rerank = bench_rank(rank_capacity, args.insert_batch, args.steps, args.repeats, tiny_item)
    print(f"{'rank PER, tiny item':<52}{rank_capacity:>10,}{t_step * 1e6:>10.0f}us")
    print(f"{'rank PER, one full re-rank (argsort)':<52}{rank_capacity:>10,}{t_rerank * 1e3:>10.0f}ms", flush=True)

    obs_shape, actions = ((34, 34, 5), 8) if args.preset == "large" else ((29, 29, 5), 4)
    print()
    print(f"{'network (C51, dueling, noisy), obs ' + 'x'.join(map(str, obs_shape)):<40}"
          f"{'acts/s @64':>12}{'updates/s @32':>15}{'  in lax.scan':>14}{'params':>11}")
    for torso in ("shallow", "deep"):
        acts, updates, scanned, params = bench_network(torso, actions, obs_shape, args.repeats)
        print(f"{torso:<40}{acts:>12,.0f}{updates:>15.1f}{scanned:>14.1f}{params:>11,}", flush=True)


if __name__ == "__main__":
    main()
