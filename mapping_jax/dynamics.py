"""Agent motion (paper eq. 1-3) and action legality.

Every action is a row of the action matrix A: a translation a (one voxel,
in the agent frame) or a rotation A_R (a quarter turn about an agent axis).
A translation moves P_T' = P_T + P_R . a; a rotation turns P_R' = P_R . A_R.
Rotations are quarter turns so that positions stay on the integer grid.

Action sets:
- "planar4": forward, backward, left, right (+x, -x, +y, -y);
- "planar8": those four and the four diagonals (+x+y, +x-y, -x+y, -x-y);
- "full": the six translations (+x, -x, +y, -y, +z, -z) and six rotations
  (+/- a quarter turn about x, y and z), the twelve rows of eq. 1.

An action is illegal if it would leave the operating area or put the agent
into the seafloor (z <= H at the new cell). Legality is tested on exactly the
pose `apply_action` produces, so the check and the move share one frame.
"""

from __future__ import annotations

import functools

import chex
import jax.numpy as jnp
import numpy as np

from mapping_jax.sensor import axis_rotation
from mapping_jax.types import EnvParams

PLANAR4 = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)]
DIAGONALS = [(1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]
AXIS_TRANSLATIONS = PLANAR4 + [(0, 0, 1), (0, 0, -1)]


@functools.lru_cache(maxsize=8)
def action_table_numpy(action_set: str) -> tuple[np.ndarray, np.ndarray]:
    """`action_table` as NumPy constants, for shapes and slices fixed at trace time."""
    if action_set == "planar4":
        translations, turns = PLANAR4, []
    elif action_set == "planar8":
        translations, turns = PLANAR4 + DIAGONALS, []
    elif action_set == "full":
        translations = AXIS_TRANSLATIONS
        turns = [(axis, sign) for axis in "xyz" for sign in (1, -1)]
    else:
        raise ValueError(f"unknown action set {action_set!r}")
    n = len(translations) + len(turns)
    moves = np.zeros((n, 3), np.int32)
    rotations = np.tile(np.eye(3, dtype=np.int32), (n, 1, 1))
    moves[: len(translations)] = translations
    for i, (axis, sign) in enumerate(turns):
        rotations[len(translations) + i] = np.rint(axis_rotation(axis, sign * np.pi / 2)).astype(np.int32)
    return moves, rotations


def action_table(params: EnvParams) -> tuple[chex.Array, chex.Array]:
    """(A, 3) int32 agent-frame translations and (A, 3, 3) int32 rotation changes A_R."""
    moves, rotations = action_table_numpy(params.action_set)
    return jnp.asarray(moves), jnp.asarray(rotations)


def has_rotations(params: EnvParams) -> bool:
    """True if some action turns the agent (otherwise P_R stays the identity)."""
    return params.action_set == "full"


def apply_action(
    position: chex.Array, rotation: chex.Array, action: chex.Array, params: EnvParams
) -> tuple[chex.Array, chex.Array]:
    """Pose after `action` (eq. 2-3), legal or not. Shapes (3,), (3, 3), () -> (3,), (3, 3)."""
    moves, turns = action_table(params)
    new_position = position + rotation @ moves[action]
    new_rotation = rotation @ turns[action]
    return new_position, new_rotation


def is_inside_and_above_floor(heights: chex.Array, position: chex.Array, params: EnvParams) -> chex.Array:
    """(...) bool: positions (..., 3) lie in the grid and above the seafloor column they are in."""
    size_x, size_y, size_z = params.grid_shape
    x, y, z = position[..., 0], position[..., 1], position[..., 2]
    inside = (x >= 0) & (x < size_x) & (y >= 0) & (y < size_y) & (z >= 0) & (z < size_z)
    floor = heights[jnp.clip(x, 0, size_x - 1), jnp.clip(y, 0, size_y - 1)]
    return inside & (z > floor)


def legal_actions(
    heights: chex.Array, position: chex.Array, rotation: chex.Array, params: EnvParams
) -> chex.Array:
    """(A,) bool: which actions keep the agent inside the area and above the seafloor."""
    moves, _ = action_table(params)
    targets = position[None, :] + moves @ rotation.T  # (A, 3): P_T + P_R . a for every a
    return is_inside_and_above_floor(heights, targets, params)
