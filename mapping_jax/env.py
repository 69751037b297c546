"""The underwater litter-mapping environment: a functional, gymnax-style API.

    obs, state = reset(key, params, maps)
    obs, state, reward, terminated, truncated, info = step(key, state, action, params)

Both are pure functions of their inputs: jit them with `params` static, vmap
them over a batch of envs (each with its own map), scan them over time.
`maps` is any map source with `sample(key) -> MapDraw` (see mapping_jax.maps).

One step (paper sections 2 and 4):
1. Legality of the requested action (`legal_action_mask`). In "terminate"
   mode an illegal action ends the episode with reward R_C = -1 and the agent
   does not move or sense. In "forbid" mode it is replaced by a uniformly
   random legal action; `info` reports the requested action, that it was
   illegal and the action taken, so a learner can store both transitions.
2. The move (eq. 2-3), then the sonar at the new pose (eq. 4-10).
3. The belief update in log-odds, and the rewards of eq. 26-29 from the
   belief after the update: R_L = (cells newly at b >= 0.999, not yet in L) / l,
   R_H = (cells newly at h <= 0.001, not yet in D) / h. A cell joins L (or D)
   once and is never paid again. Entropy, rewards and counts only change at
   the cells the rays hit, so they are updated there, not over the grid.

Episodes end by termination (a collision in "terminate" mode) or truncation
(`max_steps`); timeouts are not terminal (section 5.2).
"""

from __future__ import annotations

import math
from typing import Any

import chex
import jax
import jax.numpy as jnp

from mapping_jax.dynamics import apply_action, has_rotations, legal_actions
from mapping_jax.litter import place_litter
from mapping_jax.maps.bank import validate_source
from mapping_jax.observation import observe
from mapping_jax.sensor import binary_entropy, cast_rays, measurement_logodds
from mapping_jax.types import EnvParams, EnvState, StepNoise

Info = dict[str, chex.Array]


def init_state(
    heights: chex.Array,
    litter: chex.Array,
    position: chex.Array,
    params: EnvParams,
    map_id: chex.Array | int = -1,
    augmentation: chex.Array | int = 0,
) -> EnvState:
    """A fresh episode on a given map, litter mask and start voxel (3,), attitude P_R = I."""
    size_x, size_y, _ = params.grid_shape
    position = jnp.asarray(position, jnp.int32)
    history = jnp.full((params.breaker_window, 3), -1, jnp.int32).at[0].set(position)
    return EnvState(
        heights=jnp.asarray(heights, jnp.int32),
        litter=jnp.asarray(litter, bool),
        belief=jnp.zeros((size_x, size_y), jnp.float32),
        labelled=jnp.zeros((size_x, size_y), bool),
        discovered=jnp.zeros((size_x, size_y), bool),
        position=position,
        rotation=jnp.eye(3, dtype=jnp.int32),
        step=jnp.zeros((), jnp.int32),
        entropy_sum=jnp.asarray(size_x * size_y * math.log(2.0), jnp.float32),
        n_found=jnp.zeros((), jnp.int32),
        n_false=jnp.zeros((), jnp.int32),
        n_labelled=jnp.zeros((), jnp.int32),
        n_discovered=jnp.zeros((), jnp.int32),
        position_history=history,
        map_id=jnp.asarray(map_id, jnp.int32),
        augmentation=jnp.asarray(augmentation, jnp.int32),
    )


def start_position(key: chex.PRNGKey, params: EnvParams) -> chex.Array:
    """(3,) int32 start voxel at `params.altitude`: uniform (x, y) or the map centre."""
    size_x, size_y, _ = params.grid_shape
    if params.start == "centre":
        xy = jnp.array([size_x // 2, size_y // 2], jnp.int32)
    else:
        xy = jax.random.randint(key, (2,), 0, jnp.array([size_x, size_y]))
    return jnp.concatenate([xy, jnp.array([params.altitude], jnp.int32)])


def reset(key: chex.PRNGKey, params: EnvParams, maps: Any) -> tuple[chex.Array, EnvState]:
    """Draw a map from `maps`, fresh litter, and a start pose. Returns (obs, state).

    Raises a ValueError if `maps` cannot be used with `params` (heights out of
    0..altitude-1, wrong shape; see `mapping_jax.maps.validate_source`),
    checked whenever the maps are concrete arrays (called from Python, or
    closed over by a jitted function: then once, at trace time).
    """
    validate_source(maps, params)
    key_map, key_litter, key_start = jax.random.split(key, 3)
    draw = maps.sample(key_map)
    litter = place_litter(key_litter, draw.heights, params)
    state = init_state(draw.heights, litter, start_position(key_start, params), params, draw.map_id, draw.augmentation)
    return observe(state, params), state


def legal_action_mask(state: EnvState, params: EnvParams) -> chex.Array:
    """(A,) bool: actions that keep the agent inside the area and above the seafloor."""
    return legal_actions(state.heights, state.position, state.rotation, params)


def draw_noise(key: chex.PRNGKey, params: EnvParams) -> StepNoise:
    """All random draws of one step (see `StepNoise`), from one call to the generator."""
    uniform = jax.random.uniform(key, (params.n_rays + 1,))
    return StepNoise(
        sensor_uniform=uniform[:-1].reshape(params.n_beams, params.rays_per_beam),
        fallback_uniform=uniform[-1],
    )


def pick_legal(legal: chex.Array, uniform: chex.Array) -> chex.Array:
    """Index of the floor(u * n_legal)-th legal action: uniform over legal ones. () int32.

    With no legal action at all it returns -1 (the agent then stays put).
    """
    n_legal = jnp.sum(legal)
    rank = jnp.minimum(jnp.floor(uniform * n_legal).astype(jnp.int32), n_legal - 1)
    position_in_legal = jnp.cumsum(legal) - 1
    candidates = legal & (position_in_legal == rank)
    return jnp.where(n_legal > 0, jnp.argmax(candidates), -1).astype(jnp.int32)


def first_occurrence(cells: chex.Array, valid: chex.Array, n_cells: int) -> chex.Array:
    """(R,) bool: ray r is valid and no earlier valid ray hit the same cell.

    cells: (R,) int32 flat cell index in 0..n_cells-1 (ignored where not valid).
    Each cell keeps the smallest ray index that hit it (a scatter-min over R rays).
    """
    ray = jnp.arange(cells.shape[0], dtype=jnp.int32)
    cells = jnp.where(valid, cells, n_cells)
    owner = jnp.full(n_cells + 1, cells.shape[0], jnp.int32).at[cells].min(ray)
    return valid & (owner[cells] == ray)


def step_with_noise(
    state: EnvState, action: chex.Array, noise: StepNoise, params: EnvParams
) -> tuple[chex.Array, EnvState, chex.Array, chex.Array, chex.Array, Info]:
    """`step` with its random draws given: a deterministic function of its inputs."""
    action = jnp.asarray(action, jnp.int32)
    legal = legal_action_mask(state, params)
    in_range = (action >= 0) & (action < params.n_actions)  # jit cannot raise: out of range counts as illegal
    requested_legal = in_range & legal[jnp.clip(action, 0, params.n_actions - 1)]
    if params.collision_mode == "forbid":
        fallback = pick_legal(legal, noise.fallback_uniform)
        taken = jnp.where(requested_legal, action, fallback)
        moves = taken >= 0
        taken = jnp.where(moves, taken, jnp.clip(action, 0, params.n_actions - 1))
        terminated = jnp.zeros((), bool)
        penalty = jnp.zeros((), jnp.float32)
    else:
        taken = jnp.clip(action, 0, params.n_actions - 1)
        moves = requested_legal
        terminated = ~requested_legal
        penalty = jnp.where(requested_legal, 0.0, params.collision_penalty).astype(jnp.float32)

    new_position, new_rotation = apply_action(state.position, state.rotation, taken, params)
    position = jnp.where(moves, new_position, state.position)
    rotation = jnp.where(moves, new_rotation, state.rotation)

    # Sonar at the new pose; a collision in terminate mode senses nothing.
    hits = cast_rays(state.heights, position, rotation if has_rotations(params) else None, params)
    measured = hits.measured & moves
    size_x, size_y, _ = params.grid_shape
    cells = jnp.where(measured, hits.cell[:, 0] * size_y + hits.cell[:, 1], size_x * size_y)  # flat; off-grid if none
    increment = measurement_logodds(hits, state.litter, noise.sensor_uniform)  # dropped where cells is off-grid
    new_flat_belief = state.belief.reshape(-1).at[cells].add(increment, mode="drop")

    # Counts and rewards, evaluated once per distinct hit cell.
    first = first_occurrence(cells, measured, size_x * size_y)
    gather = lambda grid: grid.reshape(-1).at[cells].get(mode="fill", fill_value=0)
    old_l, new_l = gather(state.belief), new_flat_belief.at[cells].get(mode="fill", fill_value=0.0)
    litter_threshold = jnp.float32(params.litter_logodds)
    discovered_threshold = jnp.float32(params.discovered_logodds)
    was_certain, is_certain = old_l >= litter_threshold, new_l >= litter_threshold
    is_litter = gather(state.litter)
    change = first * (is_certain.astype(jnp.int32) - was_certain.astype(jnp.int32))
    n_found = state.n_found + jnp.sum(jnp.where(is_litter, change, 0))
    n_false = state.n_false + jnp.sum(jnp.where(is_litter, 0, change))
    newly_labelled = first & is_certain & ~gather(state.labelled)
    newly_discovered = first & (jnp.abs(new_l) >= discovered_threshold) & ~gather(state.discovered)
    entropy_change = jnp.sum(jnp.where(first, binary_entropy(new_l) - binary_entropy(old_l), 0.0))

    labelled = state.labelled.reshape(-1).at[cells].max(newly_labelled, mode="drop")
    discovered = state.discovered.reshape(-1).at[cells].max(newly_discovered, mode="drop")
    reward_litter = jnp.sum(newly_labelled) / params.litter_divisor
    reward_entropy = jnp.sum(newly_discovered) / params.entropy_divisor
    reward = (reward_litter + reward_entropy + penalty).astype(jnp.float32)

    step_count = state.step + 1
    new_state = state.replace(
        belief=new_flat_belief.reshape(size_x, size_y),
        labelled=labelled.reshape(size_x, size_y),
        discovered=discovered.reshape(size_x, size_y),
        position=position,
        rotation=rotation,
        step=step_count,
        entropy_sum=state.entropy_sum + entropy_change,
        n_found=n_found,
        n_false=n_false,
        n_labelled=state.n_labelled + jnp.sum(newly_labelled),
        n_discovered=state.n_discovered + jnp.sum(newly_discovered),
        position_history=jnp.concatenate([position[None], state.position_history[:-1]]),
    )
    truncated = (step_count >= params.max_steps) & ~terminated
    info = {
        "litter_found": n_found,
        "false_positives": n_false,
        "entropy": new_state.entropy_sum,
        "discovered": new_state.n_discovered,
        "labelled": new_state.n_labelled,
        "collision": ~requested_legal,
        "action_requested": action,
        "action_taken": taken,
        "reward_litter": reward_litter.astype(jnp.float32),
        "reward_entropy": reward_entropy.astype(jnp.float32),
    }
    return observe(new_state, params), new_state, reward, terminated, truncated, info


def step(
    key: chex.PRNGKey, state: EnvState, action: chex.Array, params: EnvParams
) -> tuple[chex.Array, EnvState, chex.Array, chex.Array, chex.Array, Info]:
    """One env step. Returns (obs, state, reward, terminated, truncated, info).

    `info` holds scalars: litter_found (true positives, b >= 0.999 and litter),
    false_positives, entropy (sum over cells, nats), discovered (|D|),
    labelled (|L|), collision (the requested action was illegal; an action
    outside 0..n_actions-1 counts as illegal, since a jitted step cannot raise),
    action_requested, action_taken, reward_litter, reward_entropy.
    """
    return step_with_noise(state, action, draw_noise(key, params), params)


def step_auto_reset(
    key: chex.PRNGKey, state: EnvState, action: chex.Array, params: EnvParams, maps: Any
) -> tuple[chex.Array, EnvState, chex.Array, chex.Array, chex.Array, Info]:
    """`step`, and a fresh episode from `maps` where this one ended (for batched training).

    The returned obs/state belong to the new episode where it ended; the last
    observation and state of the finished episode are in
    info["final_observation"] and info["final_state"] (gymnax convention).
    """
    validate_source(maps, params)
    return auto_reset(step, reset, observe, key, state, action, params, maps)


def auto_reset(step_fn, reset_fn, observe_fn, key, state, action, params, source):
    """`step_fn`, and a fresh episode (`reset_fn(key, params, source)`) where this one ended.

    For any env with this module's functional signatures (the gridworld too);
    the finished episode's last observation and state go to info["final_observation"], info["final_state"].
    """
    key_step, key_reset = jax.random.split(key)
    obs, next_state, reward, terminated, truncated, info = step_fn(key_step, state, action, params)
    _, reset_state = reset_fn(key_reset, params, source)
    done = terminated | truncated
    info = {**info, "final_observation": obs, "final_state": next_state}
    next_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, next_state)
    return observe_fn(next_state, params), next_state, reward, terminated, truncated, info
