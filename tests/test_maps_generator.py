"""Tests for the procedural TerrainGenerator (mapping_jax.maps.generator)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mapping_jax.maps import TerrainGenerator, default_bank
from mapping_jax.maps.quality import largest_component
from mapping_jax.types import EnvParams

LEVELS = (3, 13)


@pytest.fixture(scope="module")
def generator() -> TerrainGenerator:
    return TerrainGenerator.from_params(EnvParams.large())


@pytest.fixture(scope="module")
def batch(generator):
    """16 maps drawn with a jitted, vmapped sample."""
    keys = jax.random.split(jax.random.key(0), 16)
    return keys, jax.jit(jax.vmap(generator.sample))(keys)


def largest_component_fraction(mask: np.ndarray) -> float:
    """Share of True cells in the largest 8-connected component of `mask`."""
    return largest_component(mask) / mask.sum()


def test_output_shape_dtype_and_range(generator, batch):
    assert generator.shape == (32, 32) and generator.levels == LEVELS
    _, draws = batch
    heights = np.asarray(draws.heights)
    assert heights.shape == (16, 32, 32) and heights.dtype == np.int32
    assert np.all(heights.min(axis=(1, 2)) == LEVELS[0]) and np.all(heights.max(axis=(1, 2)) == LEVELS[1])
    assert np.all(np.asarray(draws.map_id) == -1) and np.all(np.asarray(draws.augmentation) == 0)


def test_deterministic_by_key_and_varied_across_keys(generator, batch):
    keys, draws = batch
    again = jax.jit(generator.sample)(keys[3])
    np.testing.assert_array_equal(again.heights, draws.heights[3])
    heights = np.asarray(draws.heights)
    assert len({h.tobytes() for h in heights}) == 16
    # Different keys give substantially different maps, not small perturbations.
    differing = [np.mean(heights[a] != heights[b]) for a in range(16) for b in range(a)]
    assert min(differing) > 0.3


def test_jit_equals_no_jit(generator, batch):
    keys, draws = batch
    eager = generator.sample(keys[5])
    np.testing.assert_array_equal(eager.heights, draws.heights[5])
    assert int(eager.map_id) == -1


def test_looks_like_the_real_maps(batch):
    """Smooth relief with connected valley channels, as in the shipped maps (both are checked)."""
    _, draws = batch
    real = np.asarray(default_bank(EnvParams.large()).heights)[::7]
    for name, maps in (("generated", np.asarray(draws.heights)), ("real", real)):
        roughness = [np.abs(np.diff(h, axis=0)).mean() + np.abs(np.diff(h, axis=1)).mean() for h in maps]
        assert 0.35 < np.median(roughness) < 1.1, (name, np.median(roughness))  # levels per cell step
        # The deepest 15% of cells (where litter goes) mostly form one connected valley network.
        connected = [largest_component_fraction(h <= np.quantile(h, 0.15)) for h in maps]
        assert np.median(connected) > 0.8, (name, np.median(connected))


def test_other_shapes_and_levels():
    generator = TerrainGenerator(shape=(20, 28), levels=(0, 23), n_branches=3, n_twigs=1)
    draw = jax.jit(generator.sample)(jax.random.key(7))
    assert draw.heights.shape == (20, 28)
    assert int(draw.heights.min()) == 0 and int(draw.heights.max()) == 23
    small = TerrainGenerator.from_params(EnvParams.small(), levels=(2, 9))
    assert small.shape == (27, 27) and small.levels == (2, 9)
    assert not jax.tree.leaves(generator)  # all fields static: nothing to batch or trace
    assert jnp.issubdtype(draw.heights.dtype, jnp.integer)


def test_largest_component_counts_8_connected_cells():
    mask = np.zeros((6, 6), bool)
    mask[0, 0] = mask[1, 1] = mask[2, 2] = True  # diagonal: one 8-connected region of 3
    mask[5, 3:6] = mask[4, 5] = True  # a separate region of 4
    assert largest_component(mask) == 4
    assert largest_component(np.zeros((3, 3), bool)) == 0
