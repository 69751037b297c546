"""Policies for evaluation: the lawn mower, random, a myopic information-gain planner, a
short-horizon expected-reward planner, the oscillation breaker of section 5.2 and an
adapter for Q-networks.

A `Policy` is a pair of pure functions, so a whole evaluation can be vmapped
over episodes and jitted (see `experiments.evaluate`):

    carry = policy.init(key, state, params)                        # once per episode
    action, carry = policy.act(key, obs, state, carry, params)      # every step

* `key`: a PRNG key, fresh for every call (all randomness comes from it);
* `obs`: the (X + 2, Y + 2, 5) float32 observation of `state` (see
  `mapping_jax.observation`);
* `state`: the `EnvState` the observation was made from (classical planners
  read the belief, the heights and the pose from it; learned agents should
  only use `obs`);
* `carry`: the policy's own memory, any pytree (use `()` for none);
* `params`: the static `EnvParams`.
`action` is a () int32 index into the action set of `params`.

`Policy.start` says where the evaluation protocol puts the agent: "centre"
(the map centre, as for every agent of the paper except the lawn mower) or
"corner" (x = 0, y = 1, the lawn mower's start).

Network weights inside a policy should be pytree leaves, not hidden in a
closure: `q_policy` stores them in a `jax.tree_util.Partial`, so the
evaluation jits once per network *structure* and only feeds new weights.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax.dynamics import action_table, apply_action, has_rotations
from mapping_jax.env import legal_action_mask, pick_legal
from mapping_jax.litter import litter_layers
from mapping_jax.sensor import binary_entropy, cast_rays
from mapping_jax.types import EnvParams, EnvState

Carry = Any
InitFn = Callable[[chex.PRNGKey, EnvState, EnvParams], Carry]
ActFn = Callable[[chex.PRNGKey, chex.Array, EnvState, Carry, EnvParams], tuple[chex.Array, Carry]]

LAWN_MOWER_START = (0, 1)  # (x, y) of the lawn mower's first cell (section 5)
LAWN_MOWER_SPACING = 3  # sideways cells between two legs


class Policy(NamedTuple):
    """A policy as two pure functions (see the module docstring).

    init(key, state, params) -> carry
    act(key, obs, state, carry, params) -> (action () int32, carry)
    start: "centre" or "corner" (x = 0, y = 1), where evaluation starts the agent.
    name: a label for tables and plots.
    """

    init: InitFn
    act: ActFn
    start: str = "centre"
    name: str = "policy"


def no_carry(key: chex.PRNGKey, state: EnvState, params: EnvParams) -> tuple:
    """`init` of a memoryless policy: the empty carry ()."""
    return ()


# ---------------------------------------------------------------------------
# Lawn mower
# ---------------------------------------------------------------------------

# Indices of the straight translations, the same in every action set
# (mapping_jax.dynamics: +x, -x, +y, -y come first).
PLUS_X, MINUS_X, PLUS_Y, MINUS_Y = 0, 1, 2, 3


@functools.lru_cache(maxsize=16)
def lawn_mower_plan(size_x: int, size_y: int, spacing: int = LAWN_MOWER_SPACING) -> tuple[np.ndarray, np.ndarray]:
    """The lawn mower's actions from (x = 0, y = 1) until the map is covered.

    Legs run along x over the whole area (X - 1 steps each), at rows
    y = 1, 1 + spacing, 1 + 2 spacing, ... while the row is inside the grid;
    between two legs the agent takes `spacing` steps in +y. Every step of the
    plan is counted (32 x 32: 11 legs of 31 steps + 10 shifts of 3 = 371
    steps; 27 x 27: 9 x 26 + 8 x 3 = 258).

    Returns:
      plan: (P,) int32 action indices (PLUS_X, MINUS_X or PLUS_Y).
      idle: (2,) int32, what the mower does after the plan: back and forth
        along its last row (one step back, one step forward, repeated), so it
        never leaves the grid and never needs an illegal move.
    """
    rows = list(range(LAWN_MOWER_START[1], size_y, spacing))
    plan: list[int] = []
    for i, _ in enumerate(rows):
        forward = PLUS_X if i % 2 == 0 else MINUS_X
        plan += [forward] * (size_x - 1)
        if i < len(rows) - 1:
            plan += [PLUS_Y] * spacing
    last_leg = PLUS_X if (len(rows) - 1) % 2 == 0 else MINUS_X
    back = MINUS_X if last_leg == PLUS_X else PLUS_X
    return np.asarray(plan, np.int32), np.asarray([back, last_leg], np.int32)


@functools.lru_cache(maxsize=16)
def lawn_mower(params: EnvParams) -> Policy:
    """The paper's lawn mower (section 5) for the grid of `params`.

    It must start at (x = 0, y = 1) (`start="corner"`) with the identity
    attitude, and it follows `lawn_mower_plan` blindly: its carry is the
    number of steps taken, () int32. It only uses the straight translations
    and only moves inside the grid at its altitude, so with every height below
    the altitude (the maps' `height_range`) it never requests an illegal action.
    Cached per `params`, so repeated evaluations reuse the compiled rollout.
    """
    size_x, size_y, _ = params.grid_shape
    plan, idle = (jnp.asarray(a) for a in lawn_mower_plan(size_x, size_y))

    def init(key: chex.PRNGKey, state: EnvState, params: EnvParams) -> chex.Array:
        return jnp.zeros((), jnp.int32)

    def act(key, obs, state, t, params):
        n = plan.shape[0]
        action = jnp.where(t < n, plan[jnp.minimum(t, n - 1)], idle[jnp.maximum(t - n, 0) % 2])
        return action.astype(jnp.int32), t + 1

    return Policy(init=init, act=act, start="corner", name="lawnmower")


# ---------------------------------------------------------------------------
# Random
# ---------------------------------------------------------------------------


def _random_act(key, obs, state, carry, params):
    legal = legal_action_mask(state, params)
    return pick_legal(legal, jax.random.uniform(key, ())), carry


def random_policy() -> Policy:
    """A uniformly random legal action every step (-1 only if none is legal)."""
    return Policy(init=no_carry, act=_random_act, start="centre", name="random")


# ---------------------------------------------------------------------------
# Myopic information gain
# ---------------------------------------------------------------------------


def expected_entropy_after(logodds: chex.Array, accuracy: chex.Array) -> chex.Array:
    """E_z[h(b')] (nats) after one measurement of accuracy c of a cell with log-odds l.

    P(z = 1) = c b + (1 - c)(1 - b), and the posterior log-odds is
    l + logit(c) for z = 1, l - logit(c) for z = 0 (eq. 9 in log-odds).
    Shapes broadcast; for b = 0.5 the result is h(c).
    """
    b = jax.nn.sigmoid(logodds)
    step = jnp.log(accuracy) - jnp.log1p(-accuracy)
    p_one = accuracy * b + (1.0 - accuracy) * (1.0 - b)
    return p_one * binary_entropy(logodds + step) + (1.0 - p_one) * binary_entropy(logodds - step)


def expected_gains(state: EnvState, params: EnvParams) -> chex.Array:
    """(A,) float32 expected entropy reduction (nats) of sensing after each action.

    For every action: the pose after it, the rays cast from there (`cast_rays`),
    and for each measuring ray with hit cell log-odds l and accuracy c the gain
    h(l) - E_z[h(l')]. Rays are treated independently, each against the current
    belief: several rays on one cell count once each (an over-estimate of the
    joint gain that favours cells seen by many rays). Illegal actions get -inf.
    """
    legal = legal_action_mask(state, params)
    n_actions = action_table(params)[0].shape[0]

    def gain(action):
        position, rotation = apply_action(state.position, state.rotation, action, params)
        hits = cast_rays(state.heights, position, rotation if has_rotations(params) else None, params)
        logodds = state.belief[hits.cell[:, 0], hits.cell[:, 1]]
        per_ray = binary_entropy(logodds) - expected_entropy_after(logodds, hits.accuracy)
        return jnp.sum(jnp.where(hits.measured, per_ray, 0.0))

    gains = jax.vmap(gain)(jnp.arange(n_actions))
    return jnp.where(legal, gains, -jnp.inf)


def greedy_policy(tolerance: float = 1e-6) -> Policy:
    """The classical myopic informative-path-planning baseline.

    Takes the legal action with the largest `expected_gains`; actions within
    `tolerance` nats of the best are tied and one of them is drawn uniformly
    with the key. Memoryless; starts at the map centre.
    """

    def act(key, obs, state, carry, params):
        gains = expected_gains(state, params)
        best = gains >= jnp.max(gains) - tolerance  # all False only if nothing is legal
        return pick_legal(best, jax.random.uniform(key, ())), carry

    return Policy(init=no_carry, act=act, start="centre", name="greedy")


# ---------------------------------------------------------------------------
# Planner: expected reward of eq. 26-29 over a short horizon, plus a value map
# ---------------------------------------------------------------------------


def litter_prior(heights: chex.Array, params: EnvParams) -> chex.Array:
    """(X, Y) float32 prior probability that each cell holds litter, from its depth layer alone.

    The expectation of `mapping_jax.litter.place_litter`'s rule with every
    count replaced by its mean: layer n (counted from the deepest level) has
    N_n cells, of which N_n p_n are accepted on average; accepted cells are
    taken deepest layer first until `litter_count` are placed, so layer n keeps
    the fraction clip((count - accepted in deeper layers) / (N_n p_n), 0, 1) of
    its accepted cells. Items still missing go to the non-accepted cells, again
    deepest first. The prior sums to `litter_count` (when the map has that many cells).
    """
    levels = params.grid_shape[2]
    layers = litter_layers(heights)
    table = np.zeros(levels, np.float32)
    given = np.asarray(params.litter_layer_probability, np.float32)[:levels]
    table[: len(given)] = given
    probs = jnp.asarray(table)
    cells = jnp.bincount(layers.reshape(-1), length=levels).astype(jnp.float32)

    def fill(expected: chex.Array, demand: chex.Array) -> chex.Array:
        before = jnp.cumsum(expected) - expected
        return jnp.clip((demand - before) / jnp.maximum(expected, 1e-9), 0.0, 1.0)

    accepted, rejected = cells * probs, cells * (1.0 - probs)
    missing = jnp.maximum(params.litter_count - jnp.sum(accepted), 0.0)
    per_layer = probs * fill(accepted, params.litter_count) + (1.0 - probs) * fill(rejected, missing)
    return per_layer[layers]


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
        jnp.where(labelled, 0.0, p_litter) / params.reward_l
        + jnp.where(discovered, 0.0, p_found) / params.reward_h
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
    value = jnp.where(state.labelled, 0.0, q) / params.reward_l + jnp.where(state.discovered, 0.0, 1.0) / params.reward_h
    return value.reshape(-1)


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


# ---------------------------------------------------------------------------
# Oscillation breaker (section 5.2)
# ---------------------------------------------------------------------------


def oscillating(position_history: chex.Array, max_revisits: int = 5) -> chex.Array:
    """() bool: some position was revisited more than `max_revisits` times in the window.

    `position_history` is `EnvState.position_history`, (W, 3) int32 with the
    current position first and -1 rows for steps not taken yet; W is
    `params.breaker_window` (22: the positions after the last 22 steps, the
    current one included). A position occurring n times in it has been
    revisited n - 1 times, so the condition is: some position occurs at least
    max_revisits + 2 = 7 times.
    """
    valid = position_history[:, 0] >= 0
    same = jnp.all(position_history[:, None, :] == position_history[None, :, :], axis=-1)
    occurrences = jnp.sum(same & valid[None, :], axis=1)
    return jnp.any(valid & (occurrences - 1 > max_revisits))


def _breaker_act(max_revisits, inner_act, key, obs, state, carry, params):
    key_policy, key_random = jax.random.split(key)
    action, carry = inner_act(key_policy, obs, state, carry, params)
    random_action = pick_legal(legal_action_mask(state, params), jax.random.uniform(key_random, ()))
    stuck = oscillating(state.position_history, max_revisits)
    return jnp.where(stuck, random_action, action).astype(jnp.int32), carry


@functools.lru_cache(maxsize=16)
def _breaker_act_for(max_revisits: int) -> Callable:
    return functools.partial(_breaker_act, max_revisits)


def with_breaker(policy: Policy, max_revisits: int = 5) -> Policy:
    """`policy`, with random legal actions while `oscillating(state.position_history)`.

    The condition is evaluated on the env's own position window before each
    action, so the random actions go on until the condition is false. The
    wrapped policy is still called every step (its carry keeps evolving, e.g.
    a recurrent state), only its action is overridden. The wrapped `act` is an
    argument of a `jax.tree_util.Partial`, so network weights inside it stay
    pytree leaves (no recompilation for new weights).
    """
    act = jax.tree_util.Partial(_breaker_act_for(int(max_revisits)), policy.act)
    return Policy(init=policy.init, act=act, start=policy.start, name=f"{policy.name}+breaker")


# ---------------------------------------------------------------------------
# Q-network adapter
# ---------------------------------------------------------------------------


def greedy_legal(q_values: chex.Array, legal: chex.Array) -> chex.Array:
    """() int32 argmax of q_values (A,) over the legal actions (argmax over all if none is legal)."""
    masked = jnp.where(legal, q_values, -jnp.inf)
    return jnp.where(jnp.any(legal), jnp.argmax(masked), jnp.argmax(q_values)).astype(jnp.int32)


def _q_act(apply_fn, network_params, key, obs, state, carry, params):
    q_values = apply_fn(network_params, obs[None])[0]
    return greedy_legal(q_values, legal_action_mask(state, params)), carry


@functools.lru_cache(maxsize=64)
def _q_act_for(apply_fn) -> Callable:
    """One `_q_act` bound to `apply_fn` per apply_fn, so equal policies have equal tree structure."""
    return functools.partial(_q_act, apply_fn)


def q_policy(apply_fn: Callable[[Any, chex.Array], chex.Array], network_params: Any, name: str = "q") -> Policy:
    """Greedy, collision-free policy of a Q-network.

    Args:
      apply_fn: apply_fn(network_params, obs (1, X + 2, Y + 2, 5)) -> q_values (1, A).
        Any function; for a flax net with extra outputs pass a small function
        that returns the Q-values. Must be deterministic (no noise).
      network_params: the weights, any pytree of arrays.
    Returns:
      A Policy taking argmax_a Q(obs, a) over the legal actions (illegal
      actions masked out), starting at the map centre. The weights are leaves
      of `policy.act` (a `jax.tree_util.Partial`), so jitted evaluations with
      new weights of the same shapes do not recompile.
    """
    try:
        bound = _q_act_for(apply_fn)
    except TypeError:  # unhashable apply_fn: works, but every q_policy call traces anew
        bound = functools.partial(_q_act, apply_fn)
    act = jax.tree_util.Partial(bound, network_params)
    return Policy(init=no_carry, act=act, start="centre", name=name)


BUILTIN = ("lawnmower", "random", "greedy", "planner")


def builtin_policy(name: str, params: EnvParams) -> Policy:
    """One of BUILTIN by name; append "+breaker" to wrap it with the oscillation breaker."""
    base, _, suffix = name.partition("+")
    if suffix not in ("", "breaker"):
        raise ValueError(f"unknown policy suffix {suffix!r} in {name!r}; only '+breaker' exists")
    makers = {
        "lawnmower": lambda: lawn_mower(params),
        "random": random_policy,
        "greedy": greedy_policy,
        "planner": planner_policy,
    }
    if base not in makers:
        raise ValueError(f"unknown policy {base!r}; built-in policies are {', '.join(BUILTIN)}")
    policy = makers[base]()
    return with_breaker(policy) if suffix == "breaker" else policy
