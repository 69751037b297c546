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
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax.dynamics import action_table, apply_action, has_rotations
from mapping_jax.env import legal_action_mask, pick_legal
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
    start: "centre", "corner" (x = 0, y = 1) or an (x, y) pair: where evaluation starts the agent.
    name: a label for tables and plots.
    """

    init: InitFn
    act: ActFn
    start: str | tuple[int, int] = "centre"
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


def blind_policy(plan: np.ndarray, after: np.ndarray, start: str | tuple[int, int], name: str) -> Policy:
    """A policy that plays the actions `plan`, then `after` over and over, whatever it observes.

    Its carry is the number of steps taken, () int32.
    """
    plan, after = jnp.asarray(plan, jnp.int32), jnp.asarray(after, jnp.int32)
    n = plan.shape[0]

    def init(key: chex.PRNGKey, state: EnvState, params: EnvParams) -> chex.Array:
        return jnp.zeros((), jnp.int32)

    def act(key, obs, state, t, params):
        action = jnp.where(t < n, plan[jnp.minimum(t, n - 1)], after[jnp.maximum(t - n, 0) % after.shape[0]])
        return action, t + 1

    return Policy(init=init, act=act, start=start, name=name)


@functools.lru_cache(maxsize=16)
def lawn_mower(params: EnvParams) -> Policy:
    """The paper's lawn mower (section 5) for the grid of `params`.

    It must start at (x = 0, y = 1) (`start="corner"`) with the identity
    attitude, and it follows `lawn_mower_plan` blindly (`blind_policy`). It
    only uses the straight translations and only moves inside the grid at its
    altitude, so with every height below the altitude (the maps'
    `height_range`) it never requests an illegal action. Cached per `params`,
    so repeated evaluations reuse the compiled rollout.
    """
    size_x, size_y, _ = params.grid_shape
    return blind_policy(*lawn_mower_plan(size_x, size_y), start="corner", name="lawnmower")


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
    """One of BUILTIN by name; append "+breaker" to wrap it with the oscillation breaker.

    "planner:H" is the planner with horizon H (default 2, `agents.planner.planner_policy`).
    """
    base, _, suffix = name.partition("+")
    if suffix not in ("", "breaker"):
        raise ValueError(f"unknown policy suffix {suffix!r} in {name!r}; only '+breaker' exists")
    base, colon, horizon = base.partition(":")
    if colon and (base != "planner" or not horizon.isdigit() or int(horizon) < 1):
        raise ValueError(f"{name!r}: only the planner takes an option, its horizon: planner:H with an integer H >= 1")
    from agents.planner import planner_policy

    makers = {
        "lawnmower": lambda: lawn_mower(params),
        "random": random_policy,
        "greedy": greedy_policy,
        "planner": lambda: planner_policy(int(horizon)) if colon else planner_policy(),
    }
    if base not in makers:
        raise ValueError(f"unknown policy {base!r}; built-in policies are {', '.join(BUILTIN)}")
    policy = makers[base]()
    if colon:
        policy = policy._replace(name=f"planner:{horizon}")
    return with_breaker(policy) if suffix == "breaker" else policy
