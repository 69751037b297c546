"""Litter placement (paper, section 5 and Figure 10).

Layers are counted from the deepest surface level of the map: layer 0 holds
the cells at the minimum height, layer 1 those one level higher, and so on.
A cell in layer n is litter with probability p_n (60%, 43%, 30%, 21%, 14%,
10%, 7% for n = 0..6; 0 above). Items are placed from the deepest layer up
until `litter_count` (63) are placed: inside the layer where the count is
reached, the accepted cells are taken in uniformly random order.

Too few cells. If the seven layers' draws accept fewer than `litter_count`
cells (a flat or very small map), the remaining items go to the cells that
were not accepted, again deepest layer first and uniformly at random within
a layer. So every map gets exactly `litter_count` items whenever it has that
many cells, and their depth prior is kept as far as the map allows.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax.types import EnvParams


def litter_layers(heights: chex.Array) -> chex.Array:
    """(X, Y) int32 layer index of each cell: height minus the map's minimum height."""
    return heights - jnp.min(heights)


def place_litter(key: chex.PRNGKey, heights: chex.Array, params: EnvParams) -> chex.Array:
    """Sample the ground-truth litter mask m for one map.

    Args:
      key: PRNG key.
      heights: (X, Y) int32 seafloor heights.
      params: uses `litter_count` and `litter_layer_probability`.
    Returns:
      (X, Y) bool mask with exactly `params.litter_count` True cells.
    """
    key_accept, key_order = jax.random.split(key)
    layers = litter_layers(heights).reshape(-1)
    probs = jnp.asarray(params.litter_layer_probability, jnp.float32)
    p = jnp.where(layers < probs.shape[0], probs[jnp.clip(layers, 0, probs.shape[0] - 1)], 0.0)
    accepted = jax.random.uniform(key_accept, layers.shape) < p
    # Sort key: accepted cells first, then deepest layer first, random within a layer.
    tie_break = jax.random.uniform(key_order, layers.shape)
    order = layers.astype(jnp.float32) + tie_break + jnp.where(accepted, 0.0, 1e4)
    _, chosen = jax.lax.top_k(-order, params.litter_count)
    mask = jnp.zeros(layers.shape, bool).at[chosen].set(True)
    return mask.reshape(heights.shape)


def remaining_reward(litter_probability: chex.Array, labelled: chex.Array, discovered: chex.Array,
                     params: EnvParams) -> chex.Array:
    """Reward a cell still pays if fully mapped (eq. 26-27): q / l_reward unless in L, plus 1 / h_reward unless in D.

    litter_probability q = P(m = 1) of the cell; shapes broadcast.
    """
    return (jnp.where(labelled, 0.0, litter_probability) / params.litter_divisor
            + jnp.where(discovered, 0.0, 1.0) / params.entropy_divisor)


def litter_prior(heights: chex.Array, params: EnvParams) -> chex.Array:
    """(X, Y) float32 prior probability that each cell holds litter, from its depth layer alone.

    The expectation of `mapping_jax.litter.place_litter`'s rule with every
    count replaced by its mean: layer n (counted from the deepest level) has
    N_n cells, of which N_n p_n are accepted on average; accepted cells are
    taken deepest layer first until `litter_count` are placed, so layer n keeps
    the fraction clip((count - accepted in deeper layers) / (N_n p_n), 0, 1) of
    its accepted cells. Items still missing go to the non-accepted cells, again
    deepest first. The prior sums to `litter_count` (when the map has that many cells).
    """
    levels = params.grid_shape[2]
    layers = litter_layers(heights)
    table = np.zeros(levels, np.float32)
    given = np.asarray(params.litter_layer_probability, np.float32)[:levels]
    table[: len(given)] = given
    probs = jnp.asarray(table)
    cells = jnp.bincount(layers.reshape(-1), length=levels).astype(jnp.float32)

    def fill(expected: chex.Array, demand: chex.Array) -> chex.Array:
        before = jnp.cumsum(expected) - expected
        return jnp.clip((demand - before) / jnp.maximum(expected, 1e-9), 0.0, 1.0)

    accepted, rejected = cells * probs, cells * (1.0 - probs)
    missing = jnp.maximum(params.litter_count - jnp.sum(accepted), 0.0)
    per_layer = probs * fill(accepted, params.litter_count) + (1.0 - probs) * fill(rejected, missing)
    return per_layer[layers]
