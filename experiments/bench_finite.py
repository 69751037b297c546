"""Health check at scale: 10^7 env steps without NaN, inf, or counters that disagree with the grids.

    python -m experiments.bench_finite [--steps 10000000] [--batch 1024] [--devices 2]

Rolls random actions (a few out of range, which count as illegal) through
`step_auto_reset` in both presets, on the shipped real maps and on 2048
maps drawn from `TerrainGenerator` (`map_sources`), the total split evenly
over the four. After every
step it checks, for every env (on device, so the check costs little):

* reward, belief, entropy and observation are finite, and the observation lies in [-1, 1];
* the counters match the grids they count: n_found / n_false = cells at
  b >= threshold that are / are not litter, n_labelled = |L|, n_discovered = |D|;
* the running entropy_sum equals the entropy of the belief summed over cells
  (up to float32 round-off, ENTROPY_TOLERANCE; the largest gap is printed).

It prints one row per (preset, maps) and exits with status 1 if any check failed.
`health_rollout` is the same check as a function (the tests run a short one).
"""

from __future__ import annotations

if __name__ == "__main__":  # before JAX starts: one XLA CPU device per core
    from mapping_jax.parallel import cpu_devices_flag

    cpu_devices_flag()

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mapping_jax import env  # noqa: E402
from mapping_jax.maps import MapBank, TerrainGenerator, default_bank  # noqa: E402
from mapping_jax.parallel import env_mesh, shard_over_envs  # noqa: E402
from mapping_jax.sensor import binary_entropy  # noqa: E402
from mapping_jax.types import EnvParams, EnvState  # noqa: E402

PROBLEMS = ("non_finite", "obs_outside_box", "count_mismatch")
ENTROPY_TOLERANCE = 0.05  # nats: float32 sums of ~700 nats over 1024 cells differ by ~1e-2 already at reset


def step_problems(obs: jax.Array, state: EnvState, reward: jax.Array, params: EnvParams) -> dict[str, jax.Array]:
    """Checks of one env after one step (before any auto-reset): bools and the entropy gap (nats)."""
    certain = state.belief >= jnp.float32(params.litter_logodds)
    counts = jnp.stack([state.n_found, state.n_false, state.n_labelled, state.n_discovered])
    recounted = jnp.stack([jnp.sum(certain & state.litter), jnp.sum(certain & ~state.litter),
                           jnp.sum(state.labelled), jnp.sum(state.discovered)])
    finite = (jnp.isfinite(reward) & jnp.all(jnp.isfinite(state.belief)) & jnp.isfinite(state.entropy_sum)
              & jnp.all(jnp.isfinite(obs)))
    return {
        "non_finite": ~finite,
        "obs_outside_box": jnp.any(jnp.abs(obs) > 1.0),
        "count_mismatch": jnp.any(counts != recounted),
        "entropy_gap": jnp.abs(state.entropy_sum - jnp.sum(binary_entropy(state.belief))),
    }


def make_health_rollout(params: EnvParams, maps, n_steps: int, mesh=None):
    """jitted (states (B,), keys (B,)) -> per-env totals: steps with each problem, episodes ended, largest entropy gap."""

    def rollout(states, keys):
        def one_step(key, state):
            key_action, key_step = jax.random.split(key)
            action = jax.random.randint(key_action, (), -1, params.n_actions + 1)  # -1 and n: out of range
            obs, next_state, reward, terminated, truncated, info = env.step_auto_reset(
                key_step, state, action, params, maps)
            checks = step_problems(info["final_observation"], info["final_state"], reward, params)
            return next_state, checks, terminated | truncated

        def body(carry, t):
            states, totals = carry
            step_keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(keys)
            states, checks, done = jax.vmap(one_step)(step_keys, states)
            totals = {
                **{name: totals[name] + checks[name] for name in PROBLEMS},
                "episodes": totals["episodes"] + done,
                "entropy_gap": jnp.maximum(totals["entropy_gap"], checks["entropy_gap"]),
            }
            return (states, totals), None

        zeros = jnp.zeros_like(states.step)  # per env, like the (sharded) inputs
        totals = {**{name: zeros for name in PROBLEMS}, "episodes": zeros,
                  "entropy_gap": jnp.zeros_like(states.entropy_sum)}
        (_, totals), _ = jax.lax.scan(body, (states, totals), jnp.arange(n_steps))
        return totals

    return jax.jit(rollout if mesh is None else shard_over_envs(rollout, mesh))


def health_rollout(params: EnvParams, maps, batch: int, n_steps: int, seed: int = 0, mesh=None) -> dict[str, float]:
    """Run the check for `batch` envs x `n_steps` steps; totals over envs (and seconds of the timed run)."""
    key_reset, key_steps = jax.random.split(jax.random.key(seed))
    _, states = jax.jit(jax.vmap(lambda k: env.reset(k, params, maps)))(jax.random.split(key_reset, batch))
    keys = jax.random.split(key_steps, batch)
    rollout = make_health_rollout(params, maps, n_steps, mesh).lower(states, keys).compile()
    start = time.perf_counter()
    totals = jax.device_get(rollout(states, keys))
    seconds = time.perf_counter() - start
    result = {name: int(np.sum(totals[name])) for name in (*PROBLEMS, "episodes")}
    return {**result, "entropy_gap": float(np.max(totals["entropy_gap"])), "steps": batch * n_steps,
            "seconds": seconds}


GENERATED_MAPS = 2048


MAP_SOURCES = ("real", "generated")


def map_source(params: EnvParams, name: str, seed: int = 0):
    """"real": the shipped real maps; "generated": `GENERATED_MAPS` maps drawn from `TerrainGenerator` before
    the rollout.

    Drawing a map at every reset inside the rollout would draw one for every
    env at every step: a vmapped auto-reset computes the reset everywhere and
    keeps it where an episode ended.
    """
    if name == "real":
        return default_bank(params)
    generator = TerrainGenerator.from_params(params)
    keys = jax.random.split(jax.random.key(seed + 1), GENERATED_MAPS)
    return MapBank(jax.jit(jax.vmap(lambda k: generator.sample(k).heights))(keys))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10_000_000, help="env steps in all (default 10^7)")
    parser.add_argument("--batch", type=int, default=1024, help="envs per rollout")
    parser.add_argument("--devices", type=int, default=None, help="devices to shard envs over (default: all)")
    args = parser.parse_args(argv)
    mesh = env_mesh(args.devices)
    batch = max(mesh.size, args.batch // mesh.size * mesh.size)
    n_steps = math.ceil(args.steps / (4 * batch))
    print(f"devices: {mesh.size} x {jax.devices()[0].platform}; {batch} envs x {n_steps} steps per row")
    header = (f"{'preset':<6} {'maps':<9} {'env steps':>11} {'episodes':>9} {'non-finite':>10} {'obs>|1|':>8} "
              f"{'count err':>9} {'max |dH| nats':>13} {'steps/s':>10}")
    print(header)
    print("-" * len(header))
    failed = False
    for preset in ("large", "small"):
        params = EnvParams.preset(preset)
        for name in MAP_SOURCES:
            r = health_rollout(params, map_source(params, name), batch, n_steps, mesh=mesh)
            failed |= any(r[p] for p in PROBLEMS) or not r["entropy_gap"] < ENTROPY_TOLERANCE
            print(f"{preset:<6} {name:<9} {r['steps']:>11,} {r['episodes']:>9,} {r['non_finite']:>10} "
                  f"{r['obs_outside_box']:>8} {r['count_mismatch']:>9} {r['entropy_gap']:>13.2e} "
                  f"{r['steps'] / r['seconds']:>10,.0f}", flush=True)
    print("FAILED" if failed else "all finite and consistent")
    return int(failed)


if __name__ == "__main__":
    sys.exit(main())
