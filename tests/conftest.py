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


@pytest.fixture
def large() -> EnvParams:
    return EnvParams.large()


@pytest.fixture
def small() -> EnvParams:
    return EnvParams.small()


@pytest.fixture
def key() -> jax.Array:
    return jax.random.key(0)
