"""Benchmark: env-steps per second of jitted, batched rollouts beside the NumPy reference.

    python -m experiments.bench_env [--batches 1 64 1024 4096 16384] [--steps 100] [--devices 2]

For each preset and batch size it runs a `lax.scan` rollout of random actions
(sharded over the CPU devices, one per core by default) and prints env-steps/s
in two modes: "state" (the step without its observation, as a learner that
rebuilds observations from stored state sees it) and "state+obs" (the
observation is built and consumed every step). The NumPy reference step runs
in the same process, and the ratio column is JAX / NumPy. Memory per env is
the size of one EnvState plus one observation.
"""

from __future__ import annotations

if __name__ == "__main__":  # before JAX starts: one XLA CPU device per core (not when imported)
    from mapping_jax.parallel import cpu_devices_flag

    cpu_devices_flag()

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mapping_jax import env  # noqa: E402
from mapping_jax.maps import default_bank  # noqa: E402
from mapping_jax.parallel import env_mesh, shard_over_envs  # noqa: E402
from mapping_jax.reference import reference_step  # noqa: E402
from mapping_jax.types import EnvParams  # noqa: E402


reset_batch = jax.jit(jax.vmap(env.reset, in_axes=(0, None, None)), static_argnums=1)  # compiled once per shape
draw_noises = jax.jit(jax.vmap(env.draw_noise, in_axes=(0, None)), static_argnums=1)


def make_rollout(params: EnvParams, n_steps: int, with_obs: bool, mesh):
    def rollout(states, keys):  # states: (B_local, ...), keys: (B_local,)
        def body(carry, _):
            states, keys, checksum = carry
            split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
            keys, action_keys, step_keys = split[:, 0], split[:, 1], split[:, 2]
            actions = jax.vmap(lambda k: jax.random.randint(k, (), 0, params.n_actions))(action_keys)
            obs, states, reward, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(step_keys, states, actions, params)
            checksum = checksum + reward + (obs.sum(axis=(1, 2, 3)) if with_obs else 0.0)  # consume all of obs
            return (states, keys, checksum), None

        init = (states, keys, jnp.zeros_like(states.step, jnp.float32))  # per-env, like the sharded inputs
        (states, keys, checksum), _ = jax.lax.scan(body, init, None, length=n_steps)
        return states, checksum

    return jax.jit(shard_over_envs(rollout, mesh))


def bench_jax(params: EnvParams, maps, batch: int, n_steps: int, with_obs: bool, mesh) -> float:
    n_dev = mesh.size if batch % mesh.size == 0 else 1
    mesh = mesh if n_dev == mesh.size else env_mesh(1)
    keys = jax.random.split(jax.random.key(0), batch)
    _, states = reset_batch(keys, params, maps)
    rollout = make_rollout(params, n_steps, with_obs, mesh)
    jax.block_until_ready(rollout(states, keys))  # compile and warm up
    start = time.perf_counter()
    jax.block_until_ready(rollout(states, jax.random.split(jax.random.key(1), batch)))
    return batch * n_steps / (time.perf_counter() - start)


def bench_numpy(params: EnvParams, maps, n_steps: int) -> float:
    _, states = reset_batch(jax.random.key(0)[None], params, maps)  # the batch-1 reset of bench_jax, compiled once
    state = jax.tree.map(lambda x: np.asarray(x[0]), states)
    rng = np.random.default_rng(0)
    drawn = jax.tree.map(np.asarray, draw_noises(jax.random.split(jax.random.key(2), n_steps), params))
    noises = [jax.tree.map(lambda x, i=i: x[i], drawn) for i in range(n_steps)]
    start = time.perf_counter()
    for noise in noises:
        state, *_ = reference_step(state, int(rng.integers(params.n_actions)), noise, params)
    return n_steps / (time.perf_counter() - start)


def bytes_per_env(params: EnvParams, maps) -> int:
    obs, state = env.reset(jax.random.key(0), params, maps)
    return sum(x.nbytes for x in jax.tree.leaves(state)) + obs.nbytes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["large", "small"], choices=["large", "small"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 64, 1024, 4096, 16384])
    parser.add_argument("--steps", type=int, default=100, help="scan length of each timed rollout")
    parser.add_argument("--numpy-steps", type=int, default=100, help="steps of the NumPy reference")
    parser.add_argument("--devices", type=int, default=None, help="devices to shard envs over (default: all)")
    args = parser.parse_args(argv)

    mesh = env_mesh(args.devices)
    print(f"devices: {mesh.size} x {jax.devices()[0].platform}")
    header = f"{'preset':<6} {'batch':>6} {'mode':<10} {'env-steps/s':>12} {'us/step':>8} {'x NumPy':>9} {'KiB/env':>8}"
    print(header)
    print("-" * len(header))
    for name in args.presets:
        params = EnvParams.preset(name)
        maps = default_bank(params)
        numpy_rate = bench_numpy(params, maps, args.numpy_steps)
        kib = bytes_per_env(params, maps) / 1024
        print(f"{name:<6} {1:>6} {'numpy ref':<10} {numpy_rate:>12,.0f} {1e6 / numpy_rate:>8.1f} {1.0:>9.1f} {kib:>8.1f}")
        for batch in args.batches:
            for with_obs in (False, True):
                rate = bench_jax(params, maps, batch, args.steps, with_obs, mesh)
                mode = "state+obs" if with_obs else "state"
                print(
                    f"{name:<6} {batch:>6} {mode:<10} {rate:>12,.0f} {1e6 / rate:>8.2f} {rate / numpy_rate:>9.0f} {kib:>8.1f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
