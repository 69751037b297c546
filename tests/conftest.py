"""Shared helpers for the tests: small random map banks, a coverage run directory, the compilation cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def fast_compile_flags(flags: tuple[str, ...] = ("--xla_backend_optimization_level=0",
                                                 "--xla_cpu_use_fusion_emitters=false",
                                                 "--xla_llvm_disable_expensive_passes=true")) -> None:
    """Add XLA CPU options that compile faster to XLA_FLAGS, before JAX starts.

    The suite's time is mostly XLA compiling small programs that then run
    briefly. LLVM optimisation level 1 instead of 2 and fusions emitted the
    older way cut its compile time by more than half (summed over tests,
    `python -m experiments.bench_tests`, one run each beside a training:
    1133 s at XLA's defaults, 751 s at level 1, 497 s with both), at about
    the same time to run; skipping LLVM's expensive passes saved another
    5-8%. Level 0 halves the compiling once more (756 s against 324 s summed,
    both beside a training), but ran the learner's blocks 8x slower (the
    gridworld learning test: 239 s against 29 s); the learner tests compile
    the programs they run hundreds of times at level 1 (`make_train`'s
    `compiler_options`, tests/test_learner.OPTIMISED). Programs compiled
    apart may differ in the last bit more often at level 0; tests that
    compare two programs' floats say how closely they agree. Subprocesses
    (CLI tests, xdist workers, notebook kernels) inherit the flags. A flag
    already in XLA_FLAGS wins; XLA aborts on flags it does not know, so a
    JAX started in a subprocess tries them first; if it fails, each alone,
    and only those it accepts are kept.
    """
    current = os.environ.get("XLA_FLAGS", "")
    wanted = [flag for flag in flags if flag.split("=")[0] not in current]
    if not wanted:
        return
    accepted = lambda trial: subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], capture_output=True,
                                            env={**os.environ, "XLA_FLAGS": trial}).returncode == 0
    if not accepted(" ".join([current, *wanted]).strip()):  # one of them is unknown here: keep those XLA knows
        wanted = [flag for flag in wanted if accepted(f"{current} {flag}".strip())]
    os.environ["XLA_FLAGS"] = " ".join([current, *wanted]).strip()


fast_compile_flags()

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 2)  # the data-parallel learner's tests; everything else uses device 0

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mapping_jax.maps.bank import MapBank  # noqa: E402
from mapping_jax.types import EnvParams  # noqa: E402


def random_bank(params: EnvParams, n: int = 4, seed: int = 0) -> MapBank:
    """n maps of independent uniform heights in the params' height range."""
    lo, hi = params.height_range
    x, y, _ = params.grid_shape
    heights = np.random.default_rng(seed).integers(lo, hi + 1, size=(n, x, y))
    return MapBank(jnp.asarray(heights, jnp.int32))


def flat_heights(params: EnvParams, level: int) -> jnp.ndarray:
    x, y, _ = params.grid_shape
    return jnp.full((x, y), level, jnp.int32)


def coverage_run(path, variant: str, seed: int, finished: bool = True):
    """A run directory as `experiments.train --config coverage` leaves it, with an untrained policy
    (`variant`: "collision_free" or "terminal"; `finished`: whether metrics.jsonl reached the total)."""
    from agents.checkpoint import save_checkpoint
    from agents.envs import make_env
    from agents.networks import make_network
    from agents.presets import get_config

    config = get_config("coverage", env=dict(collision_free=variant == "collision_free"))
    path.mkdir(parents=True)
    (path / "config.json").write_text(config.to_json())
    total = config.schedule.total_env_steps
    (path / "metrics.jsonl").write_text(json.dumps({"env_steps": total if finished else total // 2}) + "\n")
    env = make_env(config.env)
    network = make_network(config.network, env.num_actions)
    save_checkpoint(path / "policy", init_variables(network, env.obs_shape, seed), {"iteration": 1}, tag=1)
    if not finished:
        save_checkpoint(path / "checkpoints", {"step": np.zeros(())}, {"iteration": 1}, tag=1)


def init_variables(network, obs_shape: tuple[int, ...], seed: int = 0) -> dict:
    """An untrained network's variables, the same values as `network.init` run eagerly. Jitted, because
    run eagerly flax's init compiles each of its hundreds of small ops on its own; for `cpu_gamma90`'s network that
    took 47 s against 13 s for the jitted init (one measurement under load; about even for the small
    coverage network, whose second compile the persistent cache then saves)."""
    return dict(jax.jit(network.init)(jax.random.PRNGKey(seed), jnp.zeros((1,) + obs_shape)))


def pytest_configure(config):
    """Share compiled programs between tests and xdist workers (JAX's persistent compilation cache).

    Many tests build the same jitted functions (the same learner, env or
    evaluator) in separate closures or worker processes; with the cache the
    second build loads the executable instead of compiling it again. It lives
    in pytest's cache folder (.pytest_cache), so later runs start warm;
    `pytest -p no:cacheprovider` runs without it.
    """
    if getattr(config, "cache", None) is None:
        return
    jax.config.update("jax_compilation_cache_dir", str(config.cache.mkdir("jax_compilation_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture
def large() -> EnvParams:
    return EnvParams.large()


@pytest.fixture
def small() -> EnvParams:
    return EnvParams.small()


@pytest.fixture
def key() -> jax.Array:
    return jax.random.key(0)
