"""Multibeam sonar model (paper eq. 4-10): ray geometry, ray marching, Bayes update.

Geometry. K beams are fanned about the agent's x axis by the separation
s = fan / K, and each beam holds L rays spread about the y axis by
delta = opening / L (eq. 4-5, as the reference simulator spaces them):

    S[k, l] = M(x, k~ s) . M(y, l~ delta),   k~ = -(K-1)/2 .. (K-1)/2,  l~ likewise,

and in the world the ray points along P_R . S[k, l] . [0, 0, -1] (eq. 6).

Marching. Samples lie at p + a . direction for a = 0, 1/u, 2/u, ..., range,
each rounded to its voxel. Because the agent's position is an integer and
P_R is a signed permutation (90-degree rotations), the voxel of every sample
is p + P_R . round(a . S[k, l] [0, 0, -1]): the voxel offsets of each ray are
a fixed table, built once per `EnvParams` in float64. Consecutive samples in
the same voxel test the same voxel, so the table keeps only the first sample
of each run (its `a` is the distance at which the ray enters that voxel);
the march is then a fixed-size vectorised search for the first seafloor
voxel and gives exactly the result of the plain fixed-step march (the NumPy
reference checks this). For the identity attitude the voxels are further
grouped by map column, so a ray needs one height lookup per column it
crosses rather than one per voxel (`ColumnTable`).

The first sample in a seafloor voxel ends the ray. If the voxel above is
seafloor too, the ray went into the side of a column and measures nothing
(Figure 4c); otherwise cell (i, j) is measured at distance d = a. A ray whose
sample leaves the grid measures nothing.

Measurement. Accuracy c = psi^d . C_l (eq. 7), where C_l belongs to ray l by
its relative index (the centre ray gets the centre value). The measurement is
m[i, j] with probability c, else 1 - m[i, j] (eq. 8). In log-odds the Bayes
update of eq. 9 adds +logit(c) for z = 1 and -logit(c) for z = 0, so several
rays hitting one cell in one step simply add up.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mapping_jax.types import EnvParams


def axis_rotation(axis: str, angle_rad: float) -> np.ndarray:
    """M(axis, angle): (3, 3) float64 right-handed rotation about x, y or z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise ValueError(f"axis must be x, y or z, got {axis!r}")


def ray_rotations(params: EnvParams) -> np.ndarray:
    """S^ray of eq. 5: (K, L, 3, 3) float64 ray rotations relative to the agent."""
    k_rel = np.arange(params.n_beams) - (params.n_beams - 1) / 2
    l_rel = np.arange(params.rays_per_beam) - (params.rays_per_beam - 1) / 2
    separation = math.radians(params.fan_deg) / params.n_beams
    delta = math.radians(params.opening_deg) / params.rays_per_beam
    return np.array(
        [[axis_rotation("x", k * separation) @ axis_rotation("y", l * delta) for l in l_rel] for k in k_rel]
    )


def ray_directions(params: EnvParams) -> np.ndarray:
    """(K, L, 3) float64 unit directions S[k, l] . [0, 0, -1] in the agent frame."""
    return ray_rotations(params) @ np.array([0.0, 0.0, -1.0])


def sample_distances(params: EnvParams) -> np.ndarray:
    """(n,) float64 marching distances a = 0, 1/u, ..., range (range included)."""
    n = params.sensor_range * params.samples_per_voxel + 1
    return np.arange(n) / params.samples_per_voxel


def ray_accuracy_per_ray(params: EnvParams) -> np.ndarray:
    """(K, L) float64: C_l of ray l (by relative index) for every beam."""
    return np.broadcast_to(np.asarray(params.ray_accuracy), (params.n_beams, params.rays_per_beam)).copy()


@struct.dataclass
class RayTable:
    """Voxels visited by each ray for P_R = I (agent frame); rays flattened over (K, L)."""

    offsets: chex.Array  # (R, M, 3) int32 voxel offsets from the agent, R = K*L rays
    distance: chex.Array  # (R, M) float32 distance a at which the ray enters that voxel
    valid: chex.Array  # (R, M) bool, False on padding entries
    accuracy: chex.Array  # (R, M) float32 c = psi^a . C_l (eq. 7)
    log_accuracy_ratio: chex.Array  # (R, M) float32 logit(c), the log-odds step of one measurement


@functools.lru_cache(maxsize=32)
def _ray_table_numpy(params: EnvParams) -> tuple[np.ndarray, ...]:
    directions = ray_directions(params).reshape(-1, 3)  # (R, 3)
    ray_accuracy = ray_accuracy_per_ray(params).reshape(-1)  # (R,)
    a = sample_distances(params)
    voxels = np.rint(a[None, :, None] * directions[:, None, :]).astype(np.int64)  # (R, n, 3)
    runs = []
    for ray in voxels:
        first = np.ones(len(ray), bool)
        first[1:] = np.any(ray[1:] != ray[:-1], axis=1)
        runs.append(np.flatnonzero(first))
    m = max(len(r) for r in runs)
    n_rays = len(directions)
    offsets = np.zeros((n_rays, m, 3), np.int32)
    distance = np.zeros((n_rays, m), np.float64)
    valid = np.zeros((n_rays, m), bool)
    for r, idx in enumerate(runs):
        offsets[r, : len(idx)] = voxels[r, idx]
        offsets[r, len(idx) :] = voxels[r, idx[-1]]
        distance[r, : len(idx)] = a[idx]
        valid[r, : len(idx)] = True
    accuracy = params.decay_psi**distance * ray_accuracy[:, None]
    log_ratio = np.log(accuracy / (1.0 - accuracy))
    return (
        offsets,
        distance.astype(np.float32),
        valid,
        accuracy.astype(np.float32),
        log_ratio.astype(np.float32),
    )


def ray_table(params: EnvParams) -> RayTable:
    """The marching table of `params` as device arrays (built once, cached)."""
    return RayTable(*(jnp.asarray(x) for x in _ray_table_numpy(params)))


@struct.dataclass
class ColumnTable:
    """The same rays grouped by map column, for the identity attitude (planar action sets).

    All rays point downward, so inside one column a ray visits voxels at
    z0, z0 - 1, ..., z0 - n + 1 (relative to the agent). The first seafloor
    voxel of the column follows from one height lookup: the entry voxel if
    z0 <= H (a top hit when z0 == H, else a side hit), otherwise the voxel at
    z == H if the ray gets that low in this column.
    """

    offsets: chex.Array  # (R, C, 2) int32 (dx, dy) of the C columns a ray crosses, in order
    top: chex.Array  # (R, C) int32 z offset of the first voxel in the column
    depth: chex.Array  # (R, C) int32 number of voxels the ray visits in the column
    start: chex.Array  # (R, C) int32 index of the column's first voxel in the RayTable row
    valid: chex.Array  # (R, C) bool, False on padding entries


@functools.lru_cache(maxsize=32)
def _column_table_numpy(params: EnvParams) -> tuple[np.ndarray, ...]:
    offsets, _, valid, _, _ = _ray_table_numpy(params)
    rows = []
    for ray, ok in zip(offsets, valid):
        voxels = ray[ok]
        new_column = np.ones(len(voxels), bool)
        new_column[1:] = np.any(voxels[1:, :2] != voxels[:-1, :2], axis=1)
        starts = np.flatnonzero(new_column)
        depths = np.diff(np.append(starts, len(voxels)))
        if np.any(np.diff(voxels[:, 2]) > 0):
            raise ValueError("column marching needs downward rays; use a rotation-aware march")
        rows.append([(voxels[i, 0], voxels[i, 1], voxels[i, 2], n, i) for i, n in zip(starts, depths)])
    c = max(len(r) for r in rows)
    table = np.zeros((len(rows), c, 5), np.int32)
    column_valid = np.zeros((len(rows), c), bool)
    for r, row in enumerate(rows):
        table[r, : len(row)] = row
        table[r, len(row) :] = row[-1]
        column_valid[r, : len(row)] = True
    return table[..., :2], table[..., 2], table[..., 3], table[..., 4], column_valid


def column_table(params: EnvParams) -> ColumnTable:
    """The column-grouped marching table of `params` (built once, cached)."""
    return ColumnTable(*(jnp.asarray(x) for x in _column_table_numpy(params)))


@struct.dataclass
class RayHits:
    cell: chex.Array  # (R, 2) int32 (i, j) of the measured cell (meaningless where not measured)
    distance: chex.Array  # (R,) float32 distance d along the ray to the hit
    accuracy: chex.Array  # (R,) float32 c of the hit
    log_accuracy_ratio: chex.Array  # (R,) float32 logit(c) of the hit
    measured: chex.Array  # (R,) bool, the ray measured a surface cell


def _first_event(event: chex.Array) -> tuple[chex.Array, chex.Array]:
    """Index of the first True along the last axis, and whether there is one."""
    return jnp.argmax(event, axis=-1), jnp.any(event, axis=-1)


def _hits_from(table: RayTable, cell: chex.Array, voxel_index: chex.Array, measured: chex.Array) -> RayHits:
    at_hit = lambda x: jnp.take_along_axis(x, voxel_index[:, None], axis=1)[:, 0]
    return RayHits(
        cell=cell,
        distance=at_hit(table.distance),
        accuracy=at_hit(table.accuracy),
        log_accuracy_ratio=at_hit(table.log_accuracy_ratio),
        measured=measured,
    )


def cast_rays(
    heights: chex.Array, position: chex.Array, rotation: chex.Array | None, params: EnvParams
) -> RayHits:
    """March all R = K*L rays from `position` over the 2.5D map.

    Args:
      heights: (X, Y) int32 seafloor heights.
      position: (3,) int32 agent voxel.
      rotation: (3, 3) int32 attitude P_R, or None for the identity (planar action sets,
        which march column by column: one height lookup per column instead of per voxel).
      params: static configuration.
    Returns:
      RayHits with one entry per ray, rays ordered (k, l) row-major.
    """
    size_x, size_y, size_z = params.grid_shape
    table = ray_table(params)
    if rotation is None:
        columns = column_table(params)
        x = position[0] + columns.offsets[..., 0]  # (R, C)
        y = position[1] + columns.offsets[..., 1]
        top = position[2] + columns.top
        in_grid = (x >= 0) & (x < size_x) & (y >= 0) & (y < size_y)
        floor = heights[jnp.clip(x, 0, size_x - 1), jnp.clip(y, 0, size_y - 1)]
        reaches_floor = top - columns.depth < floor  # lowest voxel visited is at top - depth + 1
        event = columns.valid & (~in_grid | reaches_floor)  # the ray ends in this column
        first, ended = _first_event(event)
        at = lambda a: jnp.take_along_axis(a, first[:, None], axis=1)[:, 0]
        top_hit, floor_hit = at(top), at(floor)
        measured = ended & at(in_grid) & (top_hit >= floor_hit)  # entered from above or level with the top
        voxel_index = at(columns.start) + jnp.maximum(top_hit - floor_hit, 0)
        return _hits_from(table, jnp.stack([at(x), at(y)], axis=-1), voxel_index, measured)

    offsets = jnp.einsum("ij,rmj->rmi", rotation, table.offsets)
    voxel = position + offsets  # (R, M, 3)
    x, y, z = voxel[..., 0], voxel[..., 1], voxel[..., 2]
    in_grid = (x >= 0) & (x < size_x) & (y >= 0) & (y < size_y) & (z >= 0) & (z < size_z)
    floor = heights[jnp.clip(x, 0, size_x - 1), jnp.clip(y, 0, size_y - 1)]
    solid = in_grid & (z <= floor)
    first, ended = _first_event(table.valid & (solid | ~in_grid))
    at = lambda a: jnp.take_along_axis(a, first[:, None], axis=1)[:, 0]
    measured = ended & at(solid) & (at(z) == at(floor))  # a side hit (voxel above solid) measures nothing
    return _hits_from(table, jnp.stack([at(x), at(y)], axis=-1), first, measured)


def measurement_logodds(hits: RayHits, litter: chex.Array, sensor_uniform: chex.Array) -> chex.Array:
    """Log-odds increment of every ray's measurement (eq. 8-9).

    Args:
      hits: result of `cast_rays`.
      litter: (X, Y) bool ground truth m.
      sensor_uniform: (K, L) or (R,) float32 uniforms; ray r is correct iff u < c_r.
    Returns:
      (R,) float32: +logit(c) for z = 1, -logit(c) for z = 0, 0 where nothing was measured.
    """
    truth = litter[hits.cell[:, 0], hits.cell[:, 1]]
    correct = sensor_uniform.reshape(-1) < hits.accuracy
    z = truth == correct  # z = m if correct else 1 - m
    step = jnp.where(z, hits.log_accuracy_ratio, -hits.log_accuracy_ratio)
    return jnp.where(hits.measured, step, 0.0)


def binary_entropy(logodds: chex.Array) -> chex.Array:
    """Eq. 10 in nats from log-odds, finite everywhere: h = b softplus(-l) + (1-b) softplus(l)."""
    b = jax.nn.sigmoid(logodds)
    return b * jax.nn.softplus(-logodds) + (1.0 - b) * jax.nn.softplus(logodds)


def bayes_update(belief: chex.Array, likelihood_correct: chex.Array, z: chex.Array) -> chex.Array:
    """Eq. 9 in probability space, for tests and readers: posterior of b after measurement z.

    P(z | m=1) = c if z == 1 else 1 - c;  P(z | m=0) = 1 - c if z == 1 else c.
    """
    c = likelihood_correct
    p1 = jnp.where(z == 1, c, 1.0 - c)
    p0 = jnp.where(z == 1, 1.0 - c, c)
    return p1 * belief / (p0 * (1.0 - belief) + p1 * belief)
