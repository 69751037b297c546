"""The planner baseline: the expected reward of eq. 26-29 over a short horizon, plus a value map.

It knows the sensor model and the litter prior of section 5 (more litter in
the deeper layers) and acts from what the agent could know: the height map,
its belief, L, D and its pose, never the litter mask. `planner_policy` is the
`Policy`; `builtin_policy("planner", params)` (agents.policies) makes it by name.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from agents.policies import Policy
from mapping_jax.dynamics import action_table
from mapping_jax.env import legal_action_mask, pick_legal
from mapping_jax.litter import litter_prior, remaining_reward
from mapping_jax.sensor import cast_rays
from mapping_jax.types import EnvParams, EnvState


MAX_MEASUREMENTS = 16  # per cell and path; more are lumped into this many (see expected_cell_reward)


@functools.lru_cache(maxsize=1)
def _log_binomial_coefficients() -> np.ndarray:
    """(M + 1, M + 1) float32 log C(n, k) for n, k = 0..MAX_MEASUREMENTS, -inf where k > n."""
    m = MAX_MEASUREMENTS
    table = np.full((m + 1, m + 1), -np.inf, np.float32)
    for n in range(m + 1):
        for k in range(n + 1):
            table[n, k] = math.log(math.comb(n, k))
    return table


def expected_cell_reward(
    logodds: chex.Array,
    litter_probability: chex.Array,
    labelled: chex.Array,
    discovered: chex.Array,
    n: chex.Array,
    log_ratio: chex.Array,
    params: EnvParams,
) -> chex.Array:
    """Expected reward (eq. 26-27) a cell pays after n more measurements of log-ratio a each.

    Args (shapes broadcast):
      logodds: the cell's belief l (log-odds; the env labels and discovers by it).
      litter_probability: q = P(m = 1) given the prior and the measurements so far.
      labelled, discovered: the cell is already in L / in D (it pays that term no more).
      n: number of measurements (an integer-valued float); a: their log-ratio logit(c).
    Each measurement is correct (z = m) with probability c = sigmoid(a) (eq. 8)
    and moves l by +a (z = 1) or -a (z = 0). With K ~ Bin(n, c) correct ones,
    l' = l + a (2K - n) if m = 1 and l' = l - a (2K - n) if m = 0.
    Returns P(l' >= log 999, not in L) / l_reward + P(|l'| >= 9.233, not in D) / h_reward,
    exact for n <= MAX_MEASUREMENTS; beyond, the n measurements are lumped into
    MAX_MEASUREMENTS of log-ratio a n / MAX_MEASUREMENTS (same mean evidence;
    such a cell is nearly certain afterwards anyway).
    """
    lumped = jnp.minimum(n, MAX_MEASUREMENTS)
    c = jax.nn.sigmoid(log_ratio)[..., None]
    a = (log_ratio * n / jnp.maximum(lumped, 1.0))[..., None]
    n = lumped[..., None]
    k = jnp.arange(MAX_MEASUREMENTS + 1, dtype=jnp.float32)  # number of correct measurements
    log_choose = jnp.asarray(_log_binomial_coefficients())[lumped.astype(jnp.int32)]  # -inf for k > n
    pmf = jnp.exp(log_choose + k * jnp.log(c) + (n - k) * jnp.log1p(-c))  # (..., M + 1)
    evidence = a * (2.0 * k - n)
    l = jnp.asarray(logodds)[..., None]
    probability = lambda event: jnp.sum(jnp.where(event, pmf, 0.0), axis=-1)
    q = litter_probability
    p_litter = q * probability(l + evidence >= params.litter_logodds) + (1.0 - q) * probability(
        l - evidence >= params.litter_logodds
    )
    p_found = q * probability(jnp.abs(l + evidence) >= params.discovered_logodds) + (1.0 - q) * probability(
        jnp.abs(l - evidence) >= params.discovered_logodds
    )
    return (
        jnp.where(labelled, 0.0, p_litter) / params.litter_divisor
        + jnp.where(discovered, 0.0, p_found) / params.entropy_divisor
    ).astype(jnp.float32)


class PlannerCarry(NamedTuple):
    """What the planner computes once per episode from the height map (known a priori).

    prior_logodds: (X, Y) float32 logit of `litter_prior`, clipped to [1e-4, 1 - 1e-4].
    cells: (X * Y, R) int32 flat cell i * Y + j that ray r measures from (x, y) at the
      episode's altitude (pose index x * Y + y); X * Y where the ray measures nothing.
    log_ratio: (X * Y, R) float32 logit(c) of that measurement (0 where none).
    """

    prior_logodds: chex.Array
    cells: chex.Array
    log_ratio: chex.Array


def planner_footprints(heights: chex.Array, altitude: chex.Array, params: EnvParams) -> tuple[chex.Array, chex.Array]:
    """The sonar footprint of every (x, y) at `altitude`: (X * Y, R) cells and log-ratios (see PlannerCarry)."""
    size_x, size_y, _ = params.grid_shape
    xs, ys = jnp.meshgrid(jnp.arange(size_x), jnp.arange(size_y), indexing="ij")
    poses = jnp.stack([xs.ravel(), ys.ravel(), jnp.full(size_x * size_y, altitude)], axis=-1).astype(jnp.int32)
    hits = jax.vmap(lambda p: cast_rays(heights, p, None, params))(poses)
    cells = jnp.where(hits.measured, hits.cell[..., 0] * size_y + hits.cell[..., 1], size_x * size_y)
    return cells.astype(jnp.int32), jnp.where(hits.measured, hits.log_accuracy_ratio, 0.0)


def _planner_init(key: chex.PRNGKey, state: EnvState, params: EnvParams) -> PlannerCarry:
    if params.action_set not in ("planar4", "planar8"):
        raise ValueError(f"the planner needs a planar action set (planar4, planar8), got {params.action_set!r}")
    prior = jnp.clip(litter_prior(state.heights, params), 1e-4, 1.0 - 1e-4)
    cells, log_ratio = planner_footprints(state.heights, state.position[2], params)
    return PlannerCarry(jnp.log(prior) - jnp.log1p(-prior), cells, log_ratio)


@functools.lru_cache(maxsize=16)
def _action_sequences(params: EnvParams, horizon: int) -> np.ndarray:
    """(A^H, H, 2) int32 (dx, dy) after each step of every sequence of `horizon` actions.

    Lexicographic order, first action most significant: sequence i starts with
    action i // A^(H-1), and its first t steps are sequence i // A^(H-t) of length t.
    """
    with jax.ensure_compile_time_eval():  # may be called while tracing; the table is a constant
        moves = np.asarray(action_table(params)[0])[:, :2]
    sequences = np.array(list(itertools.product(range(len(moves)), repeat=horizon)), np.int32)
    return np.cumsum(moves[sequences], axis=1).astype(np.int32)


def path_rewards(state: EnvState, carry: PlannerCarry, offsets: chex.Array, params: EnvParams) -> chex.Array:
    """(N,) expected reward collected along N paths of t steps from the agent's position.

    offsets: (N, t, 2) int32 (dx, dy) of each step's pose from the current one.
    The reward of a path is the sum over cells of `expected_cell_reward` after
    all the measurements the path's poses make of that cell (their count n and
    mean log-ratio), against the current belief; the probability of litter is
    the posterior of the layer prior and the belief. Positions outside the map
    give -inf (the path is impossible).
    """
    size_x, size_y, _ = params.grid_shape
    n_cells = size_x * size_y
    xy = state.position[:2] + offsets  # (N, t, 2)
    inside = jnp.all((xy >= 0) & (xy < jnp.array([size_x, size_y])), axis=(1, 2))
    pose = jnp.clip(xy[..., 0], 0, size_x - 1) * size_y + jnp.clip(xy[..., 1], 0, size_y - 1)  # (N, t)
    above = jnp.all(state.heights.reshape(-1)[pose] < state.position[2], axis=1)
    logodds = state.belief.reshape(-1)
    q = jax.nn.sigmoid(carry.prior_logodds.reshape(-1) + logodds)
    labelled, discovered = state.labelled.reshape(-1), state.discovered.reshape(-1)

    def one(pose_row):
        cells = carry.cells[pose_row].reshape(-1)  # (t * R,)
        ratio = carry.log_ratio[pose_row].reshape(-1)
        hit = ratio > 0
        count = jnp.zeros(n_cells + 1).at[cells].add(hit.astype(jnp.float32))[cells]
        mean_ratio = jnp.zeros(n_cells + 1).at[cells].add(ratio)[cells] / jnp.maximum(count, 1.0)
        at = jnp.minimum(cells, n_cells - 1)
        value = expected_cell_reward(logodds[at], q[at], labelled[at], discovered[at], count, mean_ratio, params)
        return jnp.sum(jnp.where(hit, value / jnp.maximum(count, 1.0), 0.0))  # each cell once in total

    return jnp.where(inside & above, jax.vmap(one)(pose), -jnp.inf)


def remaining_value(state: EnvState, carry: PlannerCarry, params: EnvParams) -> chex.Array:
    """(X * Y,) float32 reward a cell still pays if fully mapped: q / l_reward (not in L) + 1 / h_reward (not in D)."""
    q = jax.nn.sigmoid(carry.prior_logodds + state.belief)
    return remaining_reward(q, state.labelled, state.discovered, params).reshape(-1)


def value_map(state: EnvState, carry: PlannerCarry, params: EnvParams) -> chex.Array:
    """(X * Y,) per-pose reward rate: sum over the pose's rays of remaining value x a / log 999.

    A ray of log-ratio a brings the fraction a / log 999 of the evidence that
    labels a fresh cell, so this is a crude expected reward per step of
    sensing from each pose (poses inside the seafloor get 0).
    """
    value = jnp.append(remaining_value(state, carry, params), 0.0)
    rate = jnp.sum(value[carry.cells] * carry.log_ratio, axis=1) / params.litter_logodds
    above = state.heights.reshape(-1) < state.position[2]
    return jnp.where(above, rate, 0.0)


def travel_value(state: EnvState, rate: chex.Array, reach: int, discount: float, params: EnvParams) -> chex.Array:
    """(2 reach + 1, 2 reach + 1) max over poses p of discount^d(o, p) rate[p] for every offset o from the agent.

    Entry [dx + reach, dy + reach] belongs to the cell (x + dx, y + dy). d is the
    number of moves between two cells ignoring obstacles: Chebyshev for planar8
    (diagonal moves), Manhattan for planar4.
    """
    size_x, size_y, _ = params.grid_shape
    xs, ys = jnp.meshgrid(jnp.arange(size_x), jnp.arange(size_y), indexing="ij")
    span = jnp.arange(-reach, reach + 1)
    from_x = state.position[0] + span[:, None, None, None]  # (2r+1, 1, 1, 1) against (X, Y)
    from_y = state.position[1] + span[None, :, None, None]
    dx, dy = jnp.abs(from_x - xs), jnp.abs(from_y - ys)
    distance = jnp.maximum(dx, dy) if params.action_set == "planar8" else dx + dy
    return jnp.max(discount ** distance.astype(jnp.float32) * rate.reshape(size_x, size_y), axis=(2, 3))


def planner_scores(state: EnvState, carry: PlannerCarry, params: EnvParams, horizon: int, discount: float) -> chex.Array:
    """(A,) score of each first action: the best path of `horizon` steps starting with it.

    score(path) = max_t [sum_(s <= t) discount^(s-1) (E_s - E_(s-1)) + discount^t travel(p_t)]:
    follow the path for t = 1..H steps, collecting its expected reward (E_s =
    `path_rewards` of its first s steps, E_0 = 0), then head for the best pose of
    the `value_map`, discounted by the moves from p_t (`travel_value`). Leaving
    the path at any step (not only at the horizon's end) keeps the planner from
    putting off a good move it could make now. Illegal first actions (and paths
    that leave the map or hit the seafloor) get -inf.
    """
    n_actions = params.n_actions
    travel = travel_value(state, value_map(state, carry, params), horizon, discount, params)
    offsets = jnp.asarray(_action_sequences(params, horizon)) + horizon  # (A^H, H, 2), as travel indices
    collected, previous, score = 0.0, 0.0, -jnp.inf
    for t in range(1, horizon + 1):
        rewards = path_rewards(state, carry, jnp.asarray(_action_sequences(params, t)), params)  # (A^t,)
        expanded = jnp.repeat(rewards, n_actions ** (horizon - t))  # each prefix under its A^(H-t) paths
        possible = jnp.isfinite(expanded)  # at t = H: the whole path is possible
        expanded = jnp.where(possible, expanded, 0.0)
        collected = collected + discount ** (t - 1) * (expanded - previous)
        previous = expanded
        leave = collected + discount**t * travel[offsets[:, t - 1, 0], offsets[:, t - 1, 1]]
        score = jnp.maximum(score, leave)
    score = jnp.where(possible, score, -jnp.inf)
    best = jnp.max(score.reshape(n_actions, -1), axis=1)
    return jnp.where(legal_action_mask(state, params), best, -jnp.inf)


@functools.lru_cache(maxsize=16)
def planner_policy(horizon: int = 2, discount: float = 0.9, tolerance: float = 1e-6) -> Policy:
    """A non-learned planner that knows the sensor model and the litter prior.

    Every step it scores each legal action by `planner_scores` (the expected
    reward of eq. 26-29 over the best `horizon`-step path starting with it,
    then the distance-discounted best pose of the value map) and takes the
    best; scores within `tolerance` are tied and one is drawn with the key.
    It reads only what the agent knows: the height map (for the footprints,
    the legality and the depth prior), the belief, the sets L and D and the
    pose, never the litter mask. The carry (`PlannerCarry`) holds the prior
    and the footprint of every pose, computed once per episode. Planar action
    sets only; starts at the map centre. Cached per settings, so repeated
    evaluations reuse the compiled rollout.
    """
    if horizon < 1:
        raise ValueError(f"planner horizon must be >= 1, got {horizon}")
    if not 0.0 < discount < 1.0:
        raise ValueError(f"planner discount must be in (0, 1), got {discount}")

    def act(key, obs, state, carry, params):
        scores = planner_scores(state, carry, params, horizon, discount)
        best = scores >= jnp.max(scores) - tolerance
        return pick_legal(best, jax.random.uniform(key, ())), carry

    return Policy(init=_planner_init, act=act, start="centre", name="planner")
