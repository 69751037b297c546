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
import jax.numpy as jnp

from mapping_jax.types import EnvParams, EnvState

def observe(state: EnvState, params: EnvParams) -> chex.Array:
    """(X + 2, Y + 2, 5) float32 observation of one env state.

    Built from elementwise operations only (no scatters), so XLA fuses it
    into one loop per env; the position and rotation channels compare each
    padded cell with the agent's cell instead of writing into it.
    """
    size_x, size_y, size_z = params.grid_shape
    logodds = jnp.pad(state.belief, 1)
    height = jnp.pad(2.0 * state.heights.astype(jnp.float32) / (size_z - 1) - 1.0, 1)
    interior = jnp.pad(jnp.ones((size_x, size_y), bool), 1)
    # Belief and entropy from t = exp(-|l|): b = 1 / (1 + exp(-l)), h(b) = log(1 + t) + |l| t / (1 + t).
    t = jnp.exp(-jnp.abs(logodds))
    belief = jnp.sign(logodds) * (1.0 - t) / (1.0 + t)  # 2b - 1 = tanh(l / 2)
    # float32 round-off can put h / log 2 a hair above 1 near l = 0: clip, so obs stays in the declared [-1, 1]
    scaled_entropy = jnp.minimum(2.0 * (jnp.log1p(t) + jnp.abs(logodds) * t / (1.0 + t)) / math.log(2.0) - 1.0, 1.0)
    entropy = jnp.where(interior, scaled_entropy, 0.0)

    # dx, dy: offset of every padded cell from the agent's padded cell (x + 1, y + 1).
    dx = jnp.arange(size_x + 2)[:, None] - (state.position[0] + 1)
    dy = jnp.arange(size_y + 2)[None, :] - (state.position[1] + 1)
    altitude = 2.0 * state.position[2].astype(jnp.float32) / (size_z - 1) - 1.0
    position = jnp.where((dx == 0) & (dy == 0), altitude, -1.0)
    rotation = jnp.zeros(dx.shape[:1] + dy.shape[1:], jnp.float32)
    for i in range(3):
        for j in range(3):
            rotation = jnp.where((dx == i - 1) & (dy == j - 1), state.rotation[i, j].astype(jnp.float32), rotation)
    return jnp.stack([height, belief, entropy, position, rotation], axis=-1)
