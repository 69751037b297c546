"""The agent's observation (paper eq. 25 and Figure 6).

Layout: float32 array (X + 2, Y + 2, 5), channels last, every value in [-1, 1].
Cell (i, j) of the map is at [i + 1, j + 1]; the one-cell ring around it is
padding, so the rotation patch fits when the agent is on a border.

  channel 0  height    2 (H / (Z - 1)) - 1                  (padding 0)
  channel 1  belief    2 b - 1  (= tanh(log-odds / 2))      (padding 0)
  channel 2  entropy   2 h / log 2 - 1                      (padding 0)
  channel 3  position  2 z / (Z - 1) - 1 at the agent's (x, y), -1 elsewhere
  channel 4  rotation  the 3 x 3 matrix P_R centred at the agent's (x, y), 0 elsewhere

Deviation from eq. 25: eq. 25 writes P_R / (2 pi) for the rotation, which maps
matrix entries in [-1, 1] to about [-1.32, -0.68]; entries of a rotation
matrix are already in [-1, 1], so they are used as they are.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

from mapping_jax.sensor import binary_entropy
from mapping_jax.types import EnvParams, EnvState

CHANNELS = ("height", "belief", "entropy", "position", "rotation")


def observe(state: EnvState, params: EnvParams) -> chex.Array:
    """(X + 2, Y + 2, 5) float32 observation of one env state."""
    size_z = params.grid_shape[2]
    height = 2.0 * state.heights.astype(jnp.float32) / (size_z - 1) - 1.0
    belief = jnp.tanh(0.5 * state.belief)
    entropy = 2.0 * binary_entropy(state.belief) / math.log(2.0) - 1.0
    maps = jnp.pad(jnp.stack([height, belief, entropy], axis=-1), ((1, 1), (1, 1), (0, 0)))

    x, y, z = state.position[0], state.position[1], state.position[2]
    altitude = 2.0 * z.astype(jnp.float32) / (size_z - 1) - 1.0
    position = jnp.full(maps.shape[:2], -1.0, jnp.float32).at[x + 1, y + 1].set(altitude)
    rotation = jax.lax.dynamic_update_slice(
        jnp.zeros(maps.shape[:2], jnp.float32), state.rotation.astype(jnp.float32), (x, y)
    )
    return jnp.concatenate([maps, position[..., None], rotation[..., None]], axis=-1)
