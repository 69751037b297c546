"""Shared helpers for the tests: small random map banks and rollouts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mapping_jax.maps.bank import MapBank
from mapping_jax.types import EnvParams


def random_bank(params: EnvParams, n: int = 4, seed: int = 0) -> MapBank:
    """n maps of independent uniform heights in the params' height range."""
    lo, hi = params.height_range
    x, y, _ = params.grid_shape
    heights = np.random.default_rng(seed).integers(lo, hi + 1, size=(n, x, y))
    return MapBank(jnp.asarray(heights, jnp.int32))


def flat_heights(params: EnvParams, level: int) -> jnp.ndarray:
    x, y, _ = params.grid_shape
    return jnp.full((x, y), level, jnp.int32)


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
