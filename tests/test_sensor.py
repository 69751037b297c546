"""Sensor model: closed forms (eq. 7, 9, 10) and ray hits on known geometry (Figure 4)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import flat_heights
from mapping_jax.sensor import (
    bayes_update,
    binary_entropy,
    ray_directions,
    ray_table,
    sample_distances,
)
from mapping_jax import sensor
from mapping_jax.types import EnvParams, entropy_threshold_logodds

cast_rays = jax.jit(sensor.cast_rays, static_argnums=3)  # one compile per params, not per call


def test_log_odds_update_equals_bayes_rule():
    b = jnp.linspace(0.01, 0.99, 25)
    for c in (0.6, 0.83, 0.95):
        for z in (0, 1):
            posterior = bayes_update(b, c, z)
            logit = jnp.log(b / (1 - b)) + (1 if z else -1) * math.log(c / (1 - c))
            np.testing.assert_allclose(posterior, jax.nn.sigmoid(logit), rtol=1e-5)
    # One correct-looking measurement z = 1 with c = 0.9 from b = 0.5 gives b' = 0.9.
    assert float(bayes_update(jnp.float32(0.5), 0.9, 1)) == pytest.approx(0.9)


def test_binary_entropy_closed_form_and_finite_at_extremes():
    b = np.linspace(0.001, 0.999, 101)
    expected = -(b * np.log(b) + (1 - b) * np.log(1 - b))
    np.testing.assert_allclose(binary_entropy(jnp.log(b / (1 - b))), expected, rtol=1e-4, atol=1e-6)
    assert float(binary_entropy(jnp.float32(0.0))) == pytest.approx(math.log(2))
    extreme = binary_entropy(jnp.array([-200.0, 200.0, 1e30]))
    assert np.all(np.isfinite(extreme)) and np.all(np.asarray(extreme) < 1e-30)


def test_entropy_threshold_in_logodds():
    lam = entropy_threshold_logodds(0.001)
    b = 1 / (1 + math.exp(-lam))
    assert -(b * math.log(b) + (1 - b) * math.log(1 - b)) == pytest.approx(0.001, rel=1e-9)
    assert float(binary_entropy(jnp.float32(lam))) == pytest.approx(0.001, rel=1e-3)  # float32
    with pytest.raises(ValueError, match="entropy_threshold"):
        entropy_threshold_logodds(0.8)


def test_ray_geometry_matches_equations_4_to_6(large):
    directions = ray_directions(large)
    assert directions.shape == (15, 3, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0)
    np.testing.assert_allclose(directions[7, 1], [0, 0, -1], atol=1e-12)  # the centre ray points down
    # Beams fan about x: the outermost beam is tilted by 7 separations = 7 * 82/15 degrees.
    tilt = math.degrees(math.acos(-directions[0, 1, 2]))
    assert tilt == pytest.approx(7 * 82 / 15)
    assert abs(directions[0, 1, 0]) < 1e-12 and directions[0, 1, 1] < 0  # across-track (y) only
    np.testing.assert_allclose(directions[14, 1], directions[0, 1] * [1, -1, 1], atol=1e-12)  # symmetric fan


@pytest.mark.parametrize("level", [3, 5, 9, 13])
def test_flat_floor_hit_distances(large, level):
    """Every ray on a flat floor hits at the first sample a with rint(p + a d)_z <= level."""
    position = jnp.array([16, 16, large.altitude])
    hits = cast_rays(flat_heights(large, level), position, None, large)
    a = sample_distances(large)
    for r, d in enumerate(ray_directions(large).reshape(-1, 3)):
        voxels = np.rint(np.asarray(position)[None] + a[:, None] * d[None])
        below = np.flatnonzero(voxels[:, 2] <= level)
        if len(below) == 0:  # out of range
            assert not hits.measured[r]
            continue
        n = below[0]
        assert hits.measured[r], r
        assert float(hits.distance[r]) == pytest.approx(a[n], abs=1e-6)
        np.testing.assert_array_equal(hits.cell[r], voxels[n, :2])
        c = large.decay_psi ** a[n] * large.ray_accuracy[r % 3]
        assert float(hits.accuracy[r]) == pytest.approx(c, rel=1e-6)
    # The centre ray (k=7, l=1) goes straight down: it enters level L at a = (altitude - L - 0.5) rounded up to 1/u.
    centre = 7 * 3 + 1
    expected = math.ceil((large.altitude - level - 0.5) * 3 + 1e-9) / 3
    assert float(hits.distance[centre]) == pytest.approx(expected)


def test_every_height_level_is_in_range_from_flight_altitude():
    """The presets' height range guarantees every surface cell can be measured from above."""
    for params in (EnvParams.small(), EnvParams.large()):
        lo, hi = params.height_range
        assert (lo, hi) == (3, 13)
        x, y, _ = params.grid_shape
        centre = (params.n_beams // 2) * params.rays_per_beam + params.rays_per_beam // 2
        for level in range(lo, hi + 1):
            hits = cast_rays(flat_heights(params, level), jnp.array([x // 2, y // 2, params.altitude]), None, params)
            assert bool(hits.measured[centre]), (params.grid_shape, level)
        below = cast_rays(flat_heights(params, lo - 1), jnp.array([x // 2, y // 2, params.altitude]), None, params)
        assert not bool(below.measured[centre])


def _first_column_sample(params, ray):
    """Index m of the first table entry of `ray` that enters a new (x, y) column, and its offset."""
    table = ray_table(params)
    offsets = np.asarray(table.offsets[ray])
    for m in range(1, int(table.valid[ray].sum())):
        if tuple(offsets[m, :2]) != tuple(offsets[m - 1, :2]) and tuple(offsets[m, :2]) != (0, 0):
            return m, offsets[m]
    raise AssertionError("ray never changes column")


def test_figure4a_top_voxel_is_measured_and_4c_side_hit_is_not(large):
    ray = 0  # outermost beam, first ray: strongly slanted
    m, offset = _first_column_sample(large, ray)
    position = np.array([16, 16, large.altitude])
    target = position + offset
    heights = np.zeros(large.grid_shape[:2], np.int32)
    heights[target[0], target[1]] = target[2]  # the ray enters this column at its top voxel
    hits = cast_rays(jnp.asarray(heights), jnp.asarray(position), None, large)
    assert bool(hits.measured[ray])
    np.testing.assert_array_equal(hits.cell[ray], target[:2])
    assert float(hits.distance[ray]) == pytest.approx(float(ray_table(large).distance[ray, m]))

    heights[target[0], target[1]] = target[2] + 1  # now the voxel above is seafloor: a side hit
    hits = cast_rays(jnp.asarray(heights), jnp.asarray(position), None, large)
    assert not bool(hits.measured[ray])


def test_figure4b_ray_passing_between_samples_hits_the_next_voxel(large):
    """A voxel the continuous ray clips but no 1/u sample lands in is not hit (Figure 4b)."""
    position = np.array([16, 16, large.altitude])
    fine = np.linspace(0, large.sensor_range, 20001)
    coarse = sample_distances(large)
    for ray, d in enumerate(ray_directions(large).reshape(-1, 3)):
        clipped = {tuple(v) for v in np.rint(position + fine[:, None] * d).astype(int)}
        sampled = [tuple(v) for v in np.rint(position + coarse[:, None] * d).astype(int)]
        skipped = [v for v in clipped - set(sampled) if v[:2] != tuple(position[:2])]
        if not skipped:
            continue
        sx, sy, sz = skipped[0]
        heights = np.zeros(large.grid_shape[:2], np.int32)
        heights[sx, sy] = sz  # the clipped voxel is a column top
        free = [v for v in sampled if (v[0], v[1]) == (sx, sy) and v[2] <= sz]
        if free:  # a sample does land in that column's seafloor: not this case
            continue
        hits = cast_rays(jnp.asarray(heights), jnp.asarray(position), None, large)
        hit_cell = tuple(np.asarray(hits.cell[ray]))
        assert hit_cell != (sx, sy)
        # The ray carries on and measures the floor (height 0) further out, or leaves range.
        if bool(hits.measured[ray]):
            assert heights[hit_cell] == 0
        return
    pytest.fail("no ray of the large preset clips a voxel between samples")


def test_ray_leaving_the_map_measures_nothing(large):
    heights = flat_heights(large, 3)
    hits_edge = cast_rays(heights, jnp.array([0, 0, large.altitude]), None, large)
    hits_centre = cast_rays(heights, jnp.array([16, 16, large.altitude]), None, large)
    assert int(hits_edge.measured.sum()) < int(hits_centre.measured.sum())
    cells = np.asarray(hits_edge.cell)[np.asarray(hits_edge.measured)]
    assert cells.min() >= 0


@pytest.mark.parametrize("params", [EnvParams.large(), EnvParams.small()], ids=["large", "small"])
def test_column_march_equals_voxel_march(params):
    """The planar fast path (one lookup per column) agrees with the per-voxel march at P_R = I."""
    rng = np.random.default_rng(1)
    x, y, _ = params.grid_shape
    for trial in range(20):
        heights = jnp.asarray(rng.integers(0, 16, (x, y)), jnp.int32)
        position = jnp.array([rng.integers(0, x), rng.integers(0, y), 16])
        by_column = cast_rays(heights, position, None, params)
        by_voxel = cast_rays(heights, position, jnp.eye(3, dtype=jnp.int32), params)
        np.testing.assert_array_equal(by_column.measured, by_voxel.measured)
        m = np.asarray(by_column.measured)
        assert m.any() and not m.all()  # both kinds of outcome occur on these rough maps
        np.testing.assert_array_equal(np.asarray(by_column.cell)[m], np.asarray(by_voxel.cell)[m])
        np.testing.assert_array_equal(np.asarray(by_column.distance)[m], np.asarray(by_voxel.distance)[m])
