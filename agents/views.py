"""What the Q-network sees: transforms of the observation, computed from the observation alone.

Every function here reads a batch of observations (or views made from them,
and for the mapping env's value features its EnvParams) and nothing else, so
acting, replay and evaluation are unchanged by the choice (`agents.config.NetworkConfig.view`,
`local_radius`, `move_values`, `pose_radius`):

  egocentric_view       the maps re-centred on the agent, at two scales
  value_channel         the reward each cell still pays under the litter's depth prior
  grid_egocentric_view  the coverage gridworld's maps re-centred on the agent
  local_cells           the raw cells around the agent, for the torso's dense layer
  move_values           each move's sensing rate (the planner's value map at the pose it leads to)
  pose_values           the same at any poses around the agent (`square_offsets`)
  move_windows          per move: the view's cells around the cell it leads to
  move_pose_windows     per move: the pose values around the pose it leads to
  value_fields          per move: the remaining reward around its target, weighted by distance
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax import gridworld
from mapping_jax.dynamics import action_table_numpy
from mapping_jax.litter import litter_prior, remaining_reward
from mapping_jax.sensor import cast_rays

Array = jax.Array

# Values of the egocentric channels outside the operating area: a wall of
# maximal height, no belief, nothing left to discover, nothing to gain, "outside".
_OUTSIDE = (1.0, 0.0, -1.0, 0.0, -1.0)


def agent_cell(obs: Array) -> Array:
    """(2,) int32 (x, y) map cell of the agent, read from the position channel of one obs.

    The position channel is -1 everywhere but at the agent's padded cell,
    where it is 2 z / (Z - 1) - 1 > -1 (the agent always flies at z >= 1).
    """
    flat = jnp.argmax(obs[..., 3].reshape(-1))
    width = obs.shape[1]
    return jnp.stack([flat // width - 1, flat % width - 1]).astype(jnp.int32)


def _heights_and_logodds(obs: Array, params) -> tuple[Array, Array]:
    """One (X+2, Y+2, 5) observation -> (X, Y) int32 heights and float32 log-odds l = 2 atanh(2b - 1)."""
    levels = params.grid_shape[2]
    interior = obs[1:-1, 1:-1]
    heights = jnp.round((interior[..., 0] + 1.0) * (levels - 1) / 2.0).astype(jnp.int32)
    return heights, 2.0 * jnp.arctanh(jnp.clip(interior[..., 1], -1.0 + 1e-6, 1.0 - 1e-6))


def _posterior(heights: Array, logodds: Array, params) -> Array:
    """q = P(litter) from the depth prior (`litter_prior`, clipped to [1e-4, 1 - 1e-4]) and the belief."""
    prior = jnp.clip(litter_prior(heights, params), 1e-4, 1.0 - 1e-4)
    return jax.nn.sigmoid(jnp.log(prior) - jnp.log1p(-prior) + logodds)


def value_channel(obs: Array, params) -> Array:
    """(B, X+2, Y+2, 5) observations -> (B, X, Y) float32 reward each cell still pays, scaled to [0, 1].

    `mapping_jax.litter.remaining_reward` (as the planner's `remaining_value`), read from the observation alone: the
    height channel gives the integer heights and with them the depth prior of
    the litter (`mapping_jax.litter.litter_prior`, the section-5 placement
    rule in expectation), the belief channel gives the log-odds l = 2 atanh(2b - 1).
    A cell pays q / l_reward while l < log 999 (it is not labelled litter yet),
    q = sigmoid(logit(prior) + l) the posterior of litter, and 1 / h_reward
    while |l| < the discovery threshold; the sum is divided by
    1 / l_reward + 1 / h_reward. (L and D are the env's permanent sets; from
    the observation a cell whose belief fell back below a threshold counts
    again, which the env would not pay: a feature, not the reward.)
    """
    heights, logodds = jax.vmap(lambda o: _heights_and_logodds(o, params))(obs)
    q = jax.vmap(lambda h, l: _posterior(h, l, params))(heights, logodds)
    value = remaining_reward(q, logodds >= params.litter_logodds, jnp.abs(logodds) >= params.discovered_logodds, params)
    return value / (1.0 / params.litter_divisor + 1.0 / params.entropy_divisor)


def egocentric_view(obs: Array, extra: Array | None = None) -> Array:
    """(B, X+2, Y+2, 5) observations -> (B, S, S, 8) two-scale agent-centred views ((B, S, S, 10) with `extra`).

    The map's height, belief and entropy channels (plus `extra` (B, X, Y),
    e.g. `value_channel`, when given) and an inside/outside channel are
    re-centred on the agent's cell (`agent_cell`, so the view is a function
    of the observation alone) on a 2S x 2S canvas, S = the next even number
    >= max(X, Y): from any cell the whole map is on it. Cells off the map take
    the `_OUTSIDE` values. Two S x S views of these C = 4 (5) maps are
    stacked on channels:

      channels 0..C-1   fine:   the central S x S crop (agent at [S/2, S/2]), full resolution;
      channels C..2C-1  coarse: the whole canvas, 2 x 2 average-pooled (agent in cell [S/2, S/2]).

    Translation-equivariance of the convolutions then applies to the agent's
    surroundings: "unexplored valley two cells to my left" looks the same
    wherever the agent is. Rotation and altitude channels are dropped: for the
    planar action sets they are constant.
    """
    size_x, size_y = obs.shape[1] - 2, obs.shape[2] - 2
    size = max(size_x, size_y) + max(size_x, size_y) % 2  # S
    outside = _OUTSIDE if extra is not None else _OUTSIDE[:3] + _OUTSIDE[4:]
    fill = jnp.asarray(outside, obs.dtype)
    channels = len(outside)
    extra = jnp.zeros(obs.shape[:1] + (size_x, size_y, 0), obs.dtype) if extra is None else extra[..., None]

    def one(o: Array, e: Array) -> Array:
        maps = jnp.concatenate([o[1:-1, 1:-1, :3], e, jnp.ones((size_x, size_y, 1), o.dtype)], axis=-1)
        canvas = jnp.pad(maps - fill, ((size, size), (size, size), (0, 0))) + fill
        x, y = agent_cell(o)
        view = jax.lax.dynamic_slice(canvas, (x, y, 0), (2 * size, 2 * size, channels))  # agent at [S, S]
        fine = view[size // 2: size // 2 + size, size // 2: size // 2 + size]
        coarse = view.reshape(size, 2, size, 2, channels).mean(axis=(1, 3))
        return jnp.concatenate([fine, coarse], axis=-1)

    return jax.vmap(one)(obs, extra.astype(obs.dtype))


def grid_egocentric_view(obs: Array) -> Array:
    """(B, H, W, 3) coverage-gridworld observations -> (B, 2H-1, 2W-1, 3) agent-centred views.

    The obstacle and entropy channels and an on-the-grid channel, re-centred on
    the agent's cell (`mapping_jax.gridworld.agent_cell`) so that the agent sits at
    [H-1, W-1] and the whole grid is in view from any cell. Off the grid is a
    wall: obstacle 1, entropy 0, on-the-grid 0. The agent channel is dropped
    (it would be constant). As for the mapping env's `egocentric_view`, a
    convolution then reads "the free cell left of me still has entropy" at the
    same place wherever the agent is; on the global 12 x 12 image the strided
    torsos blur the one-pixel agent away.
    """
    height, width = obs.shape[1], obs.shape[2]
    fill = jnp.asarray((1.0, 0.0, 0.0), obs.dtype)

    def one(o: Array) -> Array:
        x, y = gridworld.agent_cell(o)
        maps = jnp.stack([o[..., 0], o[..., 1], jnp.ones((height, width), o.dtype)], axis=-1)
        canvas = jnp.pad(maps - fill, ((height - 1, height - 1), (width - 1, width - 1), (0, 0))) + fill
        return jax.lax.dynamic_slice(canvas, (x, y, 0), (2 * height - 1, 2 * width - 1, 3))

    return jax.vmap(one)(obs)


VIEWS = ("global", "egocentric", "egocentric_value", "egocentric_grid")


def local_cells(view: Array, radius: int) -> Array:
    """(B, S, S, 2C) `egocentric_view`s -> (B, (2r+1)^2 C): the fine channels of the cells within `radius` of the agent.

    The torsos' first layers are strided (8x8 stride 4, or 3x3 stride 2), so
    one cell's worth of difference between the moves' targets reaches the
    dense layer only through them; these raw cells reach it directly
    (`QNetwork.local_radius`).
    """
    centre, channels = view.shape[1] // 2, view.shape[-1] // 2
    crop = view[:, centre - radius: centre + radius + 1, centre - radius: centre + radius + 1, :channels]
    return crop.reshape(crop.shape[0], -1)


def move_values(obs: Array, value: Array, params) -> Array:
    """(B, X+2, Y+2, 5) observations and their (B, X, Y) `value_channel` -> (B, A) float32 sensing rate of each move.

    For every planar move a, `agents.planner.value_map` at the pose it leads
    to (`pose_values` at the action table's offsets): the planner's estimate
    of the reward per step of sensing from there.
    """
    return pose_values(obs, value, params, planar_moves(params))


def square_offsets(radius: int) -> Array:
    """((2r+1)^2, 2) int32 (dx, dy) of every pose within `radius` moves (Chebyshev), row by row."""
    span = jnp.arange(-radius, radius + 1, dtype=jnp.int32)
    return jnp.stack(jnp.meshgrid(span, span, indexing="ij"), axis=-1).reshape(-1, 2)


def pose_values(obs: Array, value: Array, params, offsets: Array) -> Array:
    """(B, X+2, Y+2, 5) observations, their (B, X, Y) `value_channel` and (P, 2) offsets -> (B, P) sensing rates.

    At each pose agent + offset (same altitude), `agents.planner.value_map`,
    read from the observation alone: the sum over the sonar's rays from that
    pose of the reward the measured cell still pays (the value channel,
    unscaled) times the ray's log-ratio logit(c) / log 999, the fraction of
    the evidence that labels a fresh cell. Poses off the map or inside the
    seafloor get 0. Planar action sets only (the rays are cast with the
    identity attitude), as for the planner.
    """
    planar_moves(params)  # ValueError for an action set that is not planar
    size_x, size_y, levels = params.grid_shape
    scale = 1.0 / params.litter_divisor + 1.0 / params.entropy_divisor

    def one(o: Array, value: Array) -> Array:
        heights, _ = _heights_and_logodds(o, params)
        paid = jnp.append(value.reshape(-1) * scale, 0.0)  # index X * Y: no measurement
        x, y = agent_cell(o)
        z = jnp.round((o[x + 1, y + 1, 3] + 1.0) * (levels - 1) / 2.0).astype(jnp.int32)

        def rate(offset: Array) -> Array:
            tx, ty = x + offset[0], y + offset[1]
            inside = (tx >= 0) & (tx < size_x) & (ty >= 0) & (ty < size_y)
            tx, ty = jnp.clip(tx, 0, size_x - 1), jnp.clip(ty, 0, size_y - 1)
            hits = cast_rays(heights, jnp.stack([tx, ty, z]), None, params)
            cells = jnp.where(hits.measured, hits.cell[:, 0] * size_y + hits.cell[:, 1], size_x * size_y)
            ratio = jnp.where(hits.measured, hits.log_accuracy_ratio, 0.0)
            return jnp.where(inside & (heights[tx, ty] < z), jnp.sum(paid[cells] * ratio) / params.litter_logodds, 0.0)

        return jax.vmap(rate)(offsets)

    return jax.vmap(one)(obs, value)


def planar_moves(params) -> np.ndarray:
    """(A, 2) int32 (dx, dy) of the planar action set's moves, as NumPy (concrete under jit).

    ValueError for any other action set: the value features cast their rays with the identity attitude.
    """
    if params.action_set not in ("planar4", "planar8"):
        raise ValueError("move_values, pose_values and the move head need a planar action set (planar4, planar8), "
                         f"got {params.action_set!r}")
    return action_table_numpy(params.action_set)[0][:, :2]


def move_windows(view: Array, moves, radius: int) -> Array:
    """(B, S, S, 2C) `egocentric_view`s and (A, 2) moves -> (B, A, (2r+1)^2 C): per move, the fine channels of
    the cells within `radius` of the cell it leads to (`local_cells` centred on the move's target)."""
    centre, channels = view.shape[1] // 2, view.shape[-1] // 2
    crops = [view[:, centre + dx - radius: centre + dx + radius + 1, centre + dy - radius: centre + dy + radius + 1,
                  :channels] for dx, dy in moves]
    return jnp.stack(crops, axis=1).reshape(view.shape[0], len(moves), -1)


def move_pose_windows(poses: Array, moves) -> Array:
    """(B, (2R+1)^2) `pose_values` at `square_offsets(R)`, R >= 2, and (A, 2) moves -> (B, A, 9): per move,
    the values at the 3 x 3 poses around the pose it leads to (a look-ahead of one more move)."""
    side = int(round(poses.shape[1] ** 0.5))
    grid, centre = poses.reshape(-1, side, side), side // 2
    crops = [grid[:, centre + dx - 1: centre + dx + 2, centre + dy - 1: centre + dy + 2] for dx, dy in moves]
    return jnp.stack(crops, axis=1).reshape(poses.shape[0], len(moves), 9)


def value_fields(view: Array, moves, scales) -> Array:
    """(B, S, S, 10) `egocentric_view`s with the `value_channel`, (A, 2) moves and L length scales (cells)
    -> (B, A, 2L) float32: per move and scale s, the value channel's mean weighted by exp(-d / s), d the
    distance of a cell from the move's target, then s times its excess over the same mean around the agent.

    The first L say how much reward is left around where the move leads, the last L which way it lies (a
    directional derivative, of order 1 at every scale): at the large scales they point across the map to the
    unexplored valleys that the cells near the agent cannot show. Read from the coarse (2 x 2 pooled, whole
    map) value channel, whose cell (i, j) is centred (2i - S + 1/2, 2j - S + 1/2) cells from the agent; off the
    map the value is 0, and the weights are the same wherever the agent is, so the means are one matmul.
    """
    size, channels = view.shape[1], view.shape[-1] // 2
    centres = 2.0 * np.arange(size) - size + 0.5
    targets = np.concatenate([np.zeros((1, 2)), np.asarray(moves, np.float64)])  # the agent, then the moves
    dx = centres[None, :, None] - targets[:, 0, None, None]
    dy = centres[None, None, :] - targets[:, 1, None, None]
    distance = np.sqrt(dx**2 + dy**2)  # (A+1, S, S)
    weights = np.exp(-distance[:, None] / np.asarray(scales, np.float64)[None, :, None, None])  # (A+1, L, S, S)
    weights /= weights.sum(axis=(2, 3), keepdims=True)
    means = jnp.einsum("bij,klij->bkl", view[..., channels + 3], jnp.asarray(weights, view.dtype))  # (B, A+1, L)
    return jnp.concatenate([means[:, 1:], jnp.asarray(scales, view.dtype) * (means[:, 1:] - means[:, :1])], axis=-1)
