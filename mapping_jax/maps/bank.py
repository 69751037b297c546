"""Map banks: a stack of height maps that `reset` draws from.

A map source is any pytree with a `sample(key) -> MapDraw` method; `MapBank`
(real or loaded maps, each used in its 8 dihedral orientations) is the usual
one. The env never needs to know where the heights came from.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class MapDraw:
    heights: chex.Array  # (X, Y) int32 seafloor heights
    map_id: chex.Array  # () int32 index in the bank, -1 if generated
    augmentation: chex.Array  # () int32 dihedral transform 0..7 that was applied


def dihedral(heights: chex.Array, k: chex.Array) -> chex.Array:
    """Apply dihedral transform k in 0..7 to a square (X, X) map.

    k = r + 4 * f: rotate by r quarter turns (np.rot90 sense), then transpose if f = 1.
    k = 0 is the identity. Works under jit with a traced k.
    """
    rotations = [lambda h, r=r: jnp.rot90(h, r) for r in range(4)]
    rotated = jax.lax.switch(k % 4, rotations, heights)
    return jnp.where(k >= 4, rotated.T, rotated)


@struct.dataclass
class MapBank:
    heights: chex.Array  # (N, X, Y) int32 in the env's height range
    augment: bool = struct.field(pytree_node=False, default=True)  # draw one of 8 orientations

    @property
    def size(self) -> int:
        return self.heights.shape[0]

    def sample(self, key: chex.PRNGKey) -> MapDraw:
        """Uniform map index and (if augment and square) a uniform dihedral transform."""
        key_map, key_aug = jax.random.split(key)
        map_id = jax.random.randint(key_map, (), 0, self.size)
        n_aug = 8 if (self.augment and self.heights.shape[1] == self.heights.shape[2]) else 1
        aug = jax.random.randint(key_aug, (), 0, n_aug)
        return self.get(map_id, aug)

    def get(self, map_id: chex.Array, augmentation: chex.Array = 0) -> MapDraw:
        """The map with index `map_id` in orientation `augmentation` (deterministic)."""
        map_id = jnp.asarray(map_id, jnp.int32)
        augmentation = jnp.asarray(augmentation, jnp.int32)
        h = self.heights[map_id]
        if self.heights.shape[1] == self.heights.shape[2]:
            h = dihedral(h, augmentation)
        return MapDraw(heights=h.astype(jnp.int32), map_id=map_id, augmentation=augmentation)
