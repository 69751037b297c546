"""The 2D coverage gridworld of paper section 4 (Figures 7-8), functional like `mapping_jax.env`.

    bank = layout_bank(("open", "tunnel"))                 # or random_layouts(key, n, shape)
    obs, state = reset(key, params, bank)
    obs, state, reward, terminated, truncated, info = step(key, state, action, params)

An obstacle grid (white obstacles, the agent a pixel). Every free cell starts
with entropy 1; every visit of a cell multiplies its entropy by `decay` = 0.2
(it decreases by 80%), and the reward is the entropy removed. Moving into an
obstacle or off the grid is illegal: in "terminate" mode the episode ends
with reward `collision_penalty`; in "forbid" mode (collision-free training)
the move is replaced by a uniformly random legal one and `info` reports the
requested action, so a learner can store the illegal transition (Figure 9).
Episodes are truncated after `max_steps`.

Observation (H, W, 3) float32: obstacles (1 = obstacle), entropy left per
cell (0 on obstacles), the agent's cell (1 there, 0 elsewhere).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mapping_jax.env import auto_reset, pick_legal

MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], np.int32)  # up, down, left, right (row, column)
MAX_VISITS = 30  # visits are counted up to here: 0.2^30 ~ 1e-21 is "no entropy left"


@dataclasses.dataclass(frozen=True)
class GridParams:
    """Static configuration of the gridworld (hashable: pass it as a static jit argument)."""

    max_steps: int = 100
    decay: float = 0.2  # entropy multiplier per visit of a cell
    collision_mode: Literal["terminate", "forbid"] = "forbid"
    collision_penalty: float = -1.0

    def __post_init__(self) -> None:
        problems = []
        if self.max_steps < 1:
            problems.append(f"max_steps must be >= 1, got {self.max_steps}")
        if not 0.0 <= self.decay < 1.0:
            problems.append(f"decay must be in [0, 1), got {self.decay}")
        if self.collision_mode not in ("terminate", "forbid"):
            problems.append(f"collision_mode must be terminate or forbid, got {self.collision_mode!r}")
        if problems:
            raise ValueError("invalid GridParams: " + "; ".join(problems))

    @property
    def n_actions(self) -> int:
        return len(MOVES)


@struct.dataclass
class GridState:
    obstacles: chex.Array  # (H, W) bool
    visits: chex.Array  # (H, W) int32, visits of each cell (saturating at MAX_VISITS)
    position: chex.Array  # (2,) int32 (row, column)
    step: chex.Array  # () int32
    layout_id: chex.Array  # () int32 index in the layout bank


# ---------------------------------------------------------------------------
# Layouts
# ---------------------------------------------------------------------------

# In the spirit of Figure 7: '#' obstacle, '.' free; all 12 x 12 so that they share one bank.
LAYOUTS: dict[str, str] = {
    "open": "\n".join(["." * 12] * 12),
    "pillars": "\n".join(["." * 12 if r % 3 else ".#..#..#..#." for r in range(12)]),
    "rooms": "\n".join(["......#....."] * 5 + ["###.###.####"] + ["......#....."] * 6),
    "tunnel": "\n".join([
        "............", "##########..", "...........#", "..##########", "...........#", "##########..",
        "............", "..##########", "...........#", "##########..", "............", "............",
    ]),
    "cross": "\n".join(["#####..#####"] * 5 + ["............"] * 2 + ["#####..#####"] * 5),
}


def parse_layout(text: str) -> np.ndarray:
    """(H, W) bool obstacles of an ASCII layout ('#' obstacle, '.' free)."""
    rows = [r.strip() for r in text.strip().splitlines()]
    if len({len(r) for r in rows}) != 1 or not set("".join(rows)) <= {"#", "."}:
        raise ValueError("a layout is rows of equal length made of '#' (obstacle) and '.' (free)")
    grid = np.array([[c == "#" for c in r] for r in rows], bool)
    if grid.all():
        raise ValueError("a layout needs at least one free cell")
    return grid


def layout_bank(names: Sequence[str] = tuple(LAYOUTS)) -> np.ndarray:
    """(N, H, W) bool obstacles of the named `LAYOUTS`."""
    unknown = [n for n in names if n not in LAYOUTS]
    if unknown:
        raise ValueError(f"unknown layout(s) {unknown}; known: {', '.join(LAYOUTS)}")
    return np.stack([parse_layout(LAYOUTS[n]) for n in names])


def random_layouts(key: chex.PRNGKey, n: int, shape: tuple[int, int] = (12, 12), density: float = 0.15) -> np.ndarray:
    """(n, H, W) bool random layouts: obstacle walls of length 1-4 placed at random, about `density` of the cells.

    Every layout keeps at least one free cell (the centre is always free).
    """
    height, width = shape
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max)))
    grids = np.zeros((n, height, width), bool)
    for grid in grids:
        while grid.mean() < density:
            r, c, length = rng.integers(height), rng.integers(width), rng.integers(1, 5)
            if rng.random() < 0.5:
                grid[r, c:c + length] = True
            else:
                grid[r:r + length, c] = True
        grid[height // 2, width // 2] = False
    return grids


# ---------------------------------------------------------------------------
# The env
# ---------------------------------------------------------------------------


def entropy(state: GridState, params: GridParams) -> chex.Array:
    """(H, W) float32 entropy left: decay^visits on free cells, 0 on obstacles."""
    return jnp.where(state.obstacles, 0.0, jnp.float32(params.decay) ** state.visits).astype(jnp.float32)


def observe(state: GridState, params: GridParams) -> chex.Array:
    """(H, W, 3) float32: obstacles, entropy left, the agent's cell."""
    height, width = state.obstacles.shape
    agent = (jnp.arange(height)[:, None] == state.position[0]) & (jnp.arange(width)[None, :] == state.position[1])
    return jnp.stack([state.obstacles.astype(jnp.float32), entropy(state, params), agent.astype(jnp.float32)], -1)


def agent_cell(obs: chex.Array) -> chex.Array:
    """(2,) int32 (row, column) of the agent, read from the agent channel of one `observe` output."""
    flat = jnp.argmax(obs[..., 2].reshape(-1))
    return jnp.stack([flat // obs.shape[1], flat % obs.shape[1]]).astype(jnp.int32)


def legal_action_mask(state: GridState, params: GridParams) -> chex.Array:
    """(4,) bool: moves that stay on the grid and off the obstacles."""
    del params
    height, width = state.obstacles.shape
    target = state.position[None, :] + jnp.asarray(MOVES)
    inside = (target[:, 0] >= 0) & (target[:, 0] < height) & (target[:, 1] >= 0) & (target[:, 1] < width)
    free = ~state.obstacles[jnp.clip(target[:, 0], 0, height - 1), jnp.clip(target[:, 1], 0, width - 1)]
    return inside & free


def init_state(obstacles: chex.Array, position: chex.Array, layout_id: chex.Array | int = 0) -> GridState:
    """A fresh episode: nothing visited but the start cell."""
    position = jnp.asarray(position, jnp.int32)
    visits = jnp.zeros(obstacles.shape, jnp.int32).at[position[0], position[1]].set(1)
    return GridState(obstacles=jnp.asarray(obstacles, bool), visits=visits, position=position,
                     step=jnp.zeros((), jnp.int32), layout_id=jnp.asarray(layout_id, jnp.int32))


def reset(key: chex.PRNGKey, params: GridParams, bank: chex.Array) -> tuple[chex.Array, GridState]:
    """A uniformly drawn layout of `bank` (N, H, W) and a uniformly drawn free start cell."""
    key_layout, key_start = jax.random.split(key)
    layout_id = jax.random.randint(key_layout, (), 0, bank.shape[0])
    obstacles = jnp.asarray(bank)[layout_id]
    width = obstacles.shape[1]
    cell = jax.random.categorical(key_start, jnp.where(obstacles.reshape(-1), -jnp.inf, 0.0))
    state = init_state(obstacles, jnp.stack([cell // width, cell % width]), layout_id)
    return observe(state, params), state


def step(key: chex.PRNGKey, state: GridState, action: chex.Array, params: GridParams):
    """One move. Returns (obs, state, reward, terminated, truncated, info).

    info: collision (the requested action was illegal), action_requested,
    action_taken, entropy (left, summed over cells), coverage (fraction of the
    layout's free cells' entropy removed).
    """
    action = jnp.asarray(action, jnp.int32)
    legal = legal_action_mask(state, params)
    requested_legal = (action >= 0) & (action < params.n_actions) & legal[jnp.clip(action, 0, params.n_actions - 1)]
    if params.collision_mode == "forbid":
        fallback = pick_legal(legal, jax.random.uniform(key))
        taken = jnp.where(requested_legal, action, fallback)
        moves, terminated, penalty = taken >= 0, jnp.zeros((), bool), jnp.float32(0.0)
        taken = jnp.maximum(taken, 0)
    else:
        taken = jnp.clip(action, 0, params.n_actions - 1)
        moves, terminated = requested_legal, ~requested_legal
        penalty = jnp.where(requested_legal, 0.0, params.collision_penalty).astype(jnp.float32)
    position = jnp.where(moves, state.position + jnp.asarray(MOVES)[taken], state.position)
    before = entropy(state, params)
    visits = state.visits.at[position[0], position[1]].add(jnp.where(moves, 1, 0))
    new_state = state.replace(visits=jnp.minimum(visits, MAX_VISITS), position=position, step=state.step + 1)
    after = entropy(new_state, params)
    reward = (jnp.sum(before) - jnp.sum(after) + penalty).astype(jnp.float32)
    truncated = (new_state.step >= params.max_steps) & ~terminated
    free = jnp.maximum(jnp.sum(~state.obstacles), 1).astype(jnp.float32)
    info = {
        "collision": ~requested_legal,
        "action_requested": action,
        "action_taken": taken,
        "entropy": jnp.sum(after),
        "coverage": 1.0 - jnp.sum(after) / free,
    }
    return observe(new_state, params), new_state, reward, terminated, truncated, info


def step_auto_reset(key: chex.PRNGKey, state: GridState, action: chex.Array, params: GridParams, bank: chex.Array):
    """`step`, and a fresh episode from `bank` where this one ended (as `mapping_jax.env.step_auto_reset`)."""
    return auto_reset(step, reset, observe, key, state, action, params, bank)
