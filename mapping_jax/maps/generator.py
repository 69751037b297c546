"""Procedural seafloor: fractal relief with dendritic valley channels, from a key.

`TerrainGenerator(shape, levels).sample(key)` makes a fresh (X, Y) int32 map
inside jit, so `reset` can draw an unlimited stream of new maps (vmap it over
keys for a batch). It imitates the real maps shipped with the package (lidar
of the Salton Sea and GAN heat maps of it): broad rolling relief cut by
tree-like drainage channels, which are the valleys where litter collects.

How a map is made (all sizes relative to the map, so any grid size works):

1. Relief: spectral synthesis. White Gaussian noise on a grid twice the map
   size is filtered in Fourier space by |f|^-beta (beta ~ 2: smooth, fractal)
   and cropped, which removes the FFT's wrap-around; plus a gentle random tilt
   that slopes the whole area towards the channel outlet.
2. Channels: a random branching tree. A trunk enters at a random border point
   and meanders across the map (a random walk of its heading); branches leave
   random trunk vertices at 30-70 degrees, and twigs leave the branches. Every
   segment carves a Gaussian trough, deepest and widest on the trunk, and
   shallowing towards each branch tip. The carved depth is the maximum over
   segments, so crossings do not dig deeper.
3. Quantisation: min -> lo, max -> hi linearly, rounded half up (the same rule
   as `mapping_jax.maps.transform.quantise`, in jnp).
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mapping_jax.maps.bank import MapDraw


def spectral_noise(key: chex.PRNGKey, shape: tuple[int, int], beta: chex.Array) -> chex.Array:
    """(X, Y) float32 fractal noise with amplitude spectrum |f|^-beta, zero mean, unit std."""
    n_x, n_y = shape
    size = 2 * max(n_x, n_y)  # padded square grid: the crop does not wrap around
    white = jax.random.normal(key, (size, size), jnp.float32)
    fx = jnp.fft.fftfreq(size)[:, None]
    fy = jnp.fft.rfftfreq(size)[None, :]
    radius = jnp.sqrt(fx**2 + fy**2)
    amplitude = jnp.where(radius > 0, jnp.maximum(radius, 1.0 / size) ** (-beta), 0.0)
    field = jnp.fft.irfft2(jnp.fft.rfft2(white) * amplitude, s=(size, size))[:n_x, :n_y]
    field = field - field.mean()
    return field / (field.std() + 1e-6)


class _RandomPool:
    """Slices of one uniform and one normal draw, handed out in order.

    Each `jax.random` call inlines a threefry hash, which is slow to compile on
    CPU; drawing everything in two calls keeps `sample` quick to jit.
    """

    def __init__(self, key: chex.PRNGKey, n_uniform: int, n_normal: int) -> None:
        key_u, key_n = jax.random.split(key)
        self._uniform = jax.random.uniform(key_u, (n_uniform,))
        self._normal = jax.random.normal(key_n, (n_normal,))
        self._used_uniform = self._used_normal = 0

    def uniform(self, shape: tuple[int, ...] = (), low: float = 0.0, high: float = 1.0) -> chex.Array:
        size = math.prod(shape)
        values = self._uniform[self._used_uniform : self._used_uniform + size]
        self._used_uniform += size
        if self._used_uniform > self._uniform.shape[0]:
            raise RuntimeError("_RandomPool: uniform pool exhausted (a bug in the generator's count)")
        return low + (high - low) * values.reshape(shape)

    def normal(self, shape: tuple[int, ...]) -> chex.Array:
        size = math.prod(shape)
        values = self._normal[self._used_normal : self._used_normal + size]
        self._used_normal += size
        if self._used_normal > self._normal.shape[0]:
            raise RuntimeError("_RandomPool: normal pool exhausted (a bug in the generator's count)")
        return values.reshape(shape)

    def integer(self, shape: tuple[int, ...], low: int, high: int) -> chex.Array:
        """Uniform integers in low..high - 1."""
        return jnp.clip(jnp.floor(self.uniform(shape, low, high)), low, high - 1).astype(jnp.int32)


def _meander(turns: chex.Array, start: chex.Array, heading: chex.Array, step: chex.Array):
    """Random-walk polyline from (n,) heading changes (radians).

    Returns (n + 1, 2) vertices (cells) and (n + 1,) headings (radians).
    """
    headings = heading + jnp.concatenate([jnp.zeros(1), jnp.cumsum(turns)])
    moves = step * jnp.stack([jnp.cos(headings[:-1]), jnp.sin(headings[:-1])], axis=-1)
    vertices = start + jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(moves, axis=0)])
    return vertices, headings


def _segment_trough(cells: chex.Array, a: chex.Array, b: chex.Array, depth_a, depth_b, width) -> chex.Array:
    """Depth carved at (P, 2) cell centres by one segment a->b: Gaussian across, depth interpolated along."""
    ab = b - a
    t = jnp.clip(((cells - a) @ ab) / jnp.maximum(ab @ ab, 1e-9), 0.0, 1.0)
    closest = a + t[:, None] * ab
    dist_sq = jnp.sum((cells - closest) ** 2, axis=-1)
    depth = depth_a + t * (depth_b - depth_a)
    return depth * jnp.exp(-0.5 * dist_sq / width**2)


def _attach(pool: _RandomPool, vertices: chex.Array, headings: chex.Array, depths: chex.Array, n_children: int):
    """Children leaving random vertices (not the first) of each parent polyline at 30-70 degrees.

    vertices: (P, n + 1, 2), headings and depths: (P, n + 1). Returns start (P * C, 2),
    heading (P * C,) and parent depth (P * C,) for C = n_children per parent.
    """
    n_parents, n_vertices = headings.shape
    shape = (n_parents, n_children)
    index = pool.integer(shape, 1, n_vertices)
    angle = pool.uniform(shape, math.radians(30), math.radians(70))
    side = jnp.where(pool.uniform(shape) < 0.5, 1.0, -1.0)
    parent = jnp.arange(n_parents)[:, None]
    start = vertices[parent, index].reshape(-1, 2)
    heading = (headings[parent, index] + side * angle).reshape(-1)
    return start, heading, depths[parent, index].reshape(-1)


@struct.dataclass
class TerrainGenerator:
    """A map source that generates a new map per key (map_id = -1, augmentation = 0).

    Fields (all static, so the generator is a pytree without leaves):
      shape: (X, Y) grid size in cells.
      levels: (lo, hi) integer height range (e.g. `EnvParams.height_range`).
      n_branches: branches off the trunk; n_twigs: twigs off each branch.
      channel_depth: trunk depth relative to the relief's standard deviation.
      beta: spectral exponent range of the relief (higher = smoother).
    """

    shape: tuple[int, int] = struct.field(pytree_node=False)
    levels: tuple[int, int] = struct.field(pytree_node=False)
    n_branches: int = struct.field(pytree_node=False, default=5)
    n_twigs: int = struct.field(pytree_node=False, default=2)
    channel_depth: float = struct.field(pytree_node=False, default=3.0)
    beta: tuple[float, float] = struct.field(pytree_node=False, default=(2.0, 2.6))

    @classmethod
    def from_params(cls, params, levels: tuple[int, int] | None = None, **options) -> "TerrainGenerator":
        """Generator for an `EnvParams`: its X x Y grid and `levels` (default `params.height_range`)."""
        n_x, n_y, _ = params.grid_shape
        return cls(shape=(n_x, n_y), levels=tuple(levels or params.height_range), **options)

    def validate(self, params) -> "TerrainGenerator":
        """Raise a ValueError if these maps cannot be used with `params` (as `MapBank.validate`)."""
        if tuple(self.shape) != tuple(params.grid_shape[:2]):
            raise ValueError(f"generated maps are {tuple(self.shape)} but the env grid is {params.grid_shape[:2]}")
        lo, hi = self.levels
        if not 0 <= lo < hi < params.altitude:
            raise ValueError(
                f"generated heights span {lo}..{hi} but must lie in 0..{params.altitude - 1} (below the flight "
                f"altitude {params.altitude}); use levels = params.height_range = {params.height_range}"
            )
        return self

    def relief(self, key: chex.PRNGKey) -> chex.Array:
        """(X, Y) float32 relief before quantisation (arbitrary units, low = valley)."""
        n_x, n_y = self.shape
        scale = float(max(n_x, n_y))
        trunk_steps, branch_steps, twig_steps = 16, 8, 4
        n_branches, n_twigs = self.n_branches, self.n_branches * self.n_twigs
        key_relief, key_pool = jax.random.split(key)
        pool = _RandomPool(
            key_pool,
            n_uniform=8 + 4 * n_branches + 4 * n_twigs,
            n_normal=trunk_steps + n_branches * branch_steps + n_twigs * twig_steps,
        )

        # 1. Fractal relief.
        relief = spectral_noise(key_relief, (n_x, n_y), pool.uniform((), *self.beta))

        # 2. Trunk: enters at a random point of a random border, heading inwards,
        #    deepest at the outlet (vertex 0).
        side = pool.integer((), 0, 4)
        along = pool.uniform((), 0.2, 0.8)
        starts = jnp.stack([
            jnp.array([0.0, along * n_y]), jnp.array([float(n_x), along * n_y]),
            jnp.array([along * n_x, 0.0]), jnp.array([along * n_x, float(n_y)]),
        ])
        inward = jnp.array([0.0, math.pi, 0.5 * math.pi, -0.5 * math.pi])
        outlet = starts[side]
        heading = inward[side] + pool.uniform((), -0.6, 0.6)
        trunk, trunk_headings = _meander(0.25 * pool.normal((trunk_steps,)), outlet, heading, 1.1 * scale / trunk_steps)
        trunk_depth = jnp.linspace(1.0, 0.6, trunk_steps + 1)

        # Branches off the trunk, twigs off the branches; depth tapers to 0 at each tip.
        meanders = jax.vmap(_meander)
        b_start, b_heading, b_depth0 = _attach(pool, trunk[None], trunk_headings[None], trunk_depth[None], n_branches)
        branch_length = scale * pool.uniform((n_branches,), 0.25, 0.55)
        branches, branch_headings = meanders(
            0.3 * pool.normal((n_branches, branch_steps)), b_start, b_heading, branch_length / branch_steps
        )
        branch_depth = 0.7 * b_depth0[:, None] * (jnp.linspace(1.0, 0.0, branch_steps + 1) ** 0.7)[None, :]

        t_start, t_heading, t_depth0 = _attach(pool, branches, branch_headings, branch_depth, self.n_twigs)
        twig_length = scale * pool.uniform((n_twigs,), 0.1, 0.25)
        twigs, _ = meanders(0.35 * pool.normal((n_twigs, twig_steps)), t_start, t_heading, twig_length / twig_steps)
        twig_depth = 0.8 * t_depth0[:, None] * jnp.linspace(1.0, 0.0, twig_steps + 1)[None, :]

        # 3. Carve every segment: start, end, depth at both ends, width (cells).
        def segments(vertices, depths, width):
            vertices = vertices.reshape(-1, vertices.shape[-2], 2)
            depths = depths.reshape(-1, depths.shape[-1])
            a, b = vertices[:, :-1].reshape(-1, 2), vertices[:, 1:].reshape(-1, 2)
            da, db = depths[:, :-1].reshape(-1), depths[:, 1:].reshape(-1)
            return a, b, da, db, jnp.full(da.shape, width)

        parts = [
            segments(trunk, trunk_depth, 0.045 * scale),
            segments(branches, branch_depth, 0.032 * scale),
            segments(twigs, twig_depth, 0.024 * scale),
        ]
        a, b, da, db, width = (jnp.concatenate(p) for p in zip(*parts))
        gx, gy = jnp.meshgrid(jnp.arange(n_x) + 0.5, jnp.arange(n_y) + 0.5, indexing="ij")
        cells = jnp.stack([gx.ravel(), gy.ravel()], axis=-1)
        troughs = jax.vmap(_segment_trough, in_axes=(None, 0, 0, 0, 0, 0))(cells, a, b, da, db, width)
        carve = troughs.max(axis=0).reshape(n_x, n_y)

        # 4. A gentle tilt down towards the outlet, and a random channel depth.
        to_outlet = jnp.sqrt(jnp.sum((cells - outlet) ** 2, axis=-1)).reshape(n_x, n_y) / scale
        tilt = pool.uniform((), 0.0, 1.0) * to_outlet
        depth = self.channel_depth * pool.uniform((), 0.7, 1.3)
        return relief + tilt - depth * carve

    def sample(self, key: chex.PRNGKey) -> MapDraw:
        """A new (X, Y) int32 map with heights in levels, min at lo and max at hi."""
        lo, hi = self.levels
        relief = self.relief(key)
        r_min, r_max = relief.min(), relief.max()
        scaled = (relief - r_min) / jnp.maximum(r_max - r_min, 1e-6) * (hi - lo)
        heights = lo + jnp.floor(scaled + 0.5).astype(jnp.int32)
        return MapDraw(
            heights=jnp.clip(heights, lo, hi),
            map_id=jnp.asarray(-1, jnp.int32),
            augmentation=jnp.asarray(0, jnp.int32),
        )
