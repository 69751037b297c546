"""Litter placement: exact count, depth prior, determinism (section 5, Figure 10)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax.litter import litter_layers, place_litter
from mapping_jax.types import EnvParams

place = jax.jit(place_litter, static_argnums=2)


def layered_map(sizes: list[int], shape=(32, 32), top=13) -> np.ndarray:
    """A map whose layer n (height 3 + n) has sizes[n] cells; all other cells at `top`."""
    flat = np.full(shape[0] * shape[1], top, np.int32)
    start = 0
    for n, size in enumerate(sizes):
        flat[start : start + size] = 3 + n
        start += size
    return np.random.default_rng(0).permutation(flat).reshape(shape)


def paper_placement(rng: np.random.Generator, heights: np.ndarray, params: EnvParams) -> np.ndarray:
    """Section 5 read literally, with NumPy: layer by layer from the deepest, stop at the count."""
    layers = heights.reshape(-1) - heights.min()
    mask = np.zeros(layers.size, bool)
    placed = 0
    for n, p in enumerate(params.litter_layer_probability):
        for cell in rng.permutation(np.flatnonzero(layers == n)):
            if placed < params.litter_count and rng.random() < p:
                mask[cell] = True
                placed += 1
    for n in range(int(layers.max()) + 1):  # documented fill rule: deepest non-litter cells first
        for cell in rng.permutation(np.flatnonzero((layers == n) & ~mask)):
            if placed < params.litter_count:
                mask[cell] = True
                placed += 1
    return mask.reshape(heights.shape)


def test_exact_count_and_determinism(large):
    heights = jnp.asarray(np.random.default_rng(3).integers(3, 14, (32, 32)), jnp.int32)
    masks = [place(jax.random.key(i), heights, large) for i in range(20)]
    assert all(int(m.sum()) == 63 for m in masks)
    assert np.array_equal(place(jax.random.key(5), heights, large), masks[5])
    assert len({np.asarray(m).tobytes() for m in masks}) == 20


def test_deep_layer_fills_first_when_it_is_large(large):
    heights = jnp.asarray(layered_map([400, 100, 100]))
    for i in range(10):
        mask = np.asarray(place(jax.random.key(i), heights, large))
        assert np.all(np.asarray(heights)[mask] == 3)  # 400 * 0.6 >> 63: all litter in the deepest layer


def test_layer_statistics_match_a_literal_reading_of_the_paper(large):
    sizes = [20, 25, 30, 35, 40, 45, 50]
    heights = layered_map(sizes)
    layers = heights - heights.min()
    keys = jax.random.split(jax.random.key(1), 2000)
    masks = np.asarray(jax.jit(jax.vmap(lambda k: place_litter(k, jnp.asarray(heights), large)))(keys))
    ours = np.array([[m[layers == n].sum() for n in range(8)] for m in masks]).mean(0)
    rng = np.random.default_rng(2)
    theirs = np.array(
        [[m[layers == n].sum() for n in range(8)] for m in (paper_placement(rng, heights, large) for _ in range(2000))]
    ).mean(0)
    np.testing.assert_allclose(ours, theirs, atol=0.35)
    assert ours[0] > ours[3] > ours[6] > 0  # deeper layers hold more litter


def test_too_few_accepted_cells_fall_back_deepest_first():
    params = EnvParams.large(litter_layer_probability=(0.0,) * 7)  # nothing is accepted in the first pass
    heights = jnp.asarray(layered_map([30, 30, 30]))
    mask = np.asarray(place(jax.random.key(0), heights, params))
    assert mask.sum() == 63
    assert mask[np.asarray(heights) == 3].all() and mask[np.asarray(heights) == 4].all()
    assert mask[np.asarray(heights) == 5].sum() == 3


def test_layers_counted_from_the_deepest_level():
    heights = jnp.array([[7, 8], [9, 7]])
    np.testing.assert_array_equal(litter_layers(heights), [[0, 1], [2, 0]])


def test_litter_count_is_a_parameter():
    params = dataclasses.replace(EnvParams.large(), litter_count=10)
    heights = jnp.asarray(np.random.default_rng(3).integers(3, 14, (32, 32)), jnp.int32)
    assert int(place(jax.random.key(0), heights, params).sum()) == 10
