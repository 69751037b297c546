"""Policies: lawn mower path, random and greedy legality, information gain, breaker, q_policy."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.policies import (
    LAWN_MOWER_START,
    MINUS_X,
    PLUS_X,
    PLUS_Y,
    Policy,
    expected_entropy_after,
    expected_gains,
    greedy_legal,
    greedy_policy,
    lawn_mower,
    lawn_mower_plan,
    oscillating,
    q_policy,
    random_policy,
    with_breaker,
)
from mapping_jax.env import init_state, legal_action_mask, step
from mapping_jax.observation import observe
from mapping_jax.sensor import binary_entropy
from mapping_jax.types import EnvParams

# Small, fast-compiling configuration (heights must stay below the altitude 14).
SMALL = EnvParams.small(grid_shape=(12, 12, 24), n_beams=5)
LARGE = EnvParams.large(grid_shape=(12, 12, 24), n_beams=5)


def random_heights(seed: int, shape=(12, 12), lo: int = 3, hi: int = 13) -> jnp.ndarray:
    return jnp.asarray(np.random.default_rng(seed).integers(lo, hi + 1, shape), jnp.int32)


def state_at(heights, xy, params, litter=None):
    litter = jnp.zeros(heights.shape, bool) if litter is None else litter
    return init_state(heights, litter, jnp.array([xy[0], xy[1], params.altitude]), params)


@functools.partial(jax.jit, static_argnames="params")
def gains_of(state, params):
    """`expected_gains` jitted (run eagerly, every op of the ray casting compiles on its own)."""
    return expected_gains(state, params)


def rollout(policy: Policy, state, params, steps: int, seed: int = 0):
    """Python loop; returns states (steps + 1), actions requested, legal masks before each step."""
    key = jax.random.PRNGKey(seed)
    key, sub = jax.random.split(key)
    carry = policy.init(sub, state, params)
    act = jax.jit(lambda k, o, s, c: policy.act(k, o, s, c, params))
    env_step = jax.jit(lambda k, s, a: step(k, s, a, params))
    obs_legal = jax.jit(lambda s: (observe(s, params), legal_action_mask(s, params)))
    states, actions, legal = [state], [], []
    for _ in range(steps):
        key, k_act, k_env = jax.random.split(key, 3)
        obs, legal_now = obs_legal(state)
        action, carry = act(k_act, obs, state, carry)
        legal.append(np.asarray(legal_now))
        actions.append(int(action))
        _, state, *_ = env_step(k_env, state, action)
        states.append(state)
    return states, np.array(actions), np.array(legal)


# ---------------------------------------------------------------------------
# Lawn mower
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("size_x, size_y, expected", [(32, 32, 11 * 31 + 10 * 3), (27, 27, 9 * 26 + 8 * 3)])
def test_lawn_mower_plan_lengths(size_x, size_y, expected):
    plan, _ = lawn_mower_plan(size_x, size_y)
    assert len(plan) == expected


def test_lawn_mower_path_legs_shifts_coverage_and_legality():
    params = SMALL
    size_x, size_y, _ = params.grid_shape
    plan, idle = lawn_mower_plan(size_x, size_y)
    extra = 6
    state = state_at(random_heights(0), LAWN_MOWER_START, params)
    states, actions, legal = rollout(lawn_mower(params), state, params, len(plan) + extra)
    xy = np.array([np.asarray(s.position[:2]) for s in states])

    assert tuple(xy[0]) == LAWN_MOWER_START
    assert np.all(legal[np.arange(len(actions)), actions]), "the lawn mower asked for an illegal action"
    np.testing.assert_array_equal(actions[: len(plan)], plan)
    # Legs: full sweeps along x at rows 1, 4, 7, 10, alternating direction; 3-step +y shifts between.
    rows = list(range(1, size_y, 3))
    assert rows == [1, 4, 7, 10]
    t = 0
    for i, row in enumerate(rows):
        leg = actions[t : t + size_x - 1]
        assert np.all(leg == (PLUS_X if i % 2 == 0 else MINUS_X))
        assert np.all(xy[t : t + size_x, 1] == row)
        assert xy[t + size_x - 1, 0] == (size_x - 1 if i % 2 == 0 else 0)
        t += size_x - 1
        if i < len(rows) - 1:
            assert np.all(actions[t : t + 3] == PLUS_Y)
            t += 3
    assert t == len(plan)
    # Covered: every cell of the grid lies within 1 row of a leg (the swath is far wider).
    visited_rows = set(xy[:, 1].tolist())
    assert all(min(abs(y - r) for r in visited_rows) <= 1 for y in range(size_y))
    assert set(xy[xy[:, 1] == 1, 0].tolist()) == set(range(size_x))
    # After the plan: back and forth along the last row, inside the grid.
    tail = xy[len(plan) :]
    assert np.all(tail[:, 1] == rows[-1])
    assert len(set(map(tuple, tail))) == 2
    np.testing.assert_array_equal(actions[len(plan) :], np.resize(idle, extra))


def test_lawn_mower_readings_retrace_the_sweep_or_run_it_along_y():
    from experiments.lawn_mower_readings import readings

    params = SMALL
    ours, retrace, along_y = readings(params).values()
    plan, _ = lawn_mower_plan(*params.grid_shape[:2])
    state = state_at(random_heights(0), LAWN_MOWER_START, params)
    xy_ours = np.array([np.asarray(s.position[:2]) for s in rollout(ours, state, params, len(plan))[0]])
    states, actions, legal = rollout(retrace, state, params, 2 * len(plan) + 3)
    xy = np.array([np.asarray(s.position[:2]) for s in states])
    assert np.all(legal[np.arange(len(actions)), actions])
    np.testing.assert_array_equal(xy[: len(plan) + 1], xy_ours)  # the sweep, then the same cells backwards
    np.testing.assert_array_equal(xy[len(plan) : 2 * len(plan) + 1], xy_ours[::-1])
    np.testing.assert_array_equal(xy[2 * len(plan) :], xy_ours[:4])  # and the sweep again
    start = state_at(random_heights(0), (1, 0), params)
    states, actions, legal = rollout(along_y, start, params, len(plan))
    assert np.all(legal[np.arange(len(actions)), actions])
    np.testing.assert_array_equal(np.array([np.asarray(s.position[:2]) for s in states]), xy_ours[:, ::-1])


# ---------------------------------------------------------------------------
# Random and greedy: never illegal
# ---------------------------------------------------------------------------


def test_random_policy_never_illegal_and_uses_several_actions():
    params = LARGE
    # A rugged map with high columns next to the start, so many actions are illegal.
    heights = random_heights(1, lo=3, hi=14 + 3).clip(3, 13)
    heights = heights.at[::2, ::3].set(14)  # columns up to the altitude: illegal to enter
    heights = heights.at[6, 6].set(3)
    state = state_at(heights, (6, 6), params)
    states, actions, legal = rollout(random_policy(), state, params, 40, seed=3)
    assert np.all(legal[np.arange(len(actions)), actions])
    assert len(set(actions.tolist())) >= 4
    assert (~legal).any(), "the test map should make some actions illegal"


def test_random_policy_is_uniform_over_legal_actions():
    params = LARGE
    heights = jnp.full((12, 12), 5, jnp.int32).at[0, :].set(14)
    state = state_at(heights, (1, 5), params)  # -x and both -x diagonals are illegal
    legal = np.asarray(legal_action_mask(state, params))
    assert legal.sum() == 5
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    actions = np.asarray(jax.jit(jax.vmap(lambda k: random_policy().act(k, None, state, (), params)[0]))(keys))
    counts = np.bincount(actions, minlength=params.n_actions)
    assert np.all(counts[~legal] == 0)
    assert np.all(np.abs(counts[legal] / 4000 - 0.2) < 0.03)


def test_greedy_never_illegal():
    params = LARGE
    heights = random_heights(2).at[::3, ::2].set(14)
    heights = heights.at[6, 6].set(4)
    state = state_at(heights, (6, 6), params)
    states, actions, legal = rollout(greedy_policy(), state, params, 25, seed=1)
    assert np.all(legal[np.arange(len(actions)), actions])


# ---------------------------------------------------------------------------
# Greedy: expected information gain
# ---------------------------------------------------------------------------


def test_expected_entropy_one_ray_closed_form():
    # Prior b = 0.5: the posterior is c or 1 - c whatever z is, so E[h(b')] = h(c).
    for c in (0.6, 0.83, 0.95):
        h_c = -(c * math.log(c) + (1 - c) * math.log(1 - c))
        assert float(expected_entropy_after(jnp.float32(0.0), jnp.float32(c))) == pytest.approx(h_c, rel=1e-5)
    # General b: sum over z of P(z) h(posterior), with the posterior from Bayes' rule in probabilities.
    b, c = 0.8, 0.9
    p1 = c * b + (1 - c) * (1 - b)
    post1, post0 = c * b / p1, (1 - c) * b / (1 - p1)
    h = lambda q: -(q * math.log(q) + (1 - q) * math.log(1 - q))
    expected = p1 * h(post1) + (1 - p1) * h(post0)
    got = float(expected_entropy_after(jnp.float32(math.log(b / (1 - b))), jnp.float32(c)))
    assert got == pytest.approx(expected, rel=1e-5)
    # Certain cells gain nothing.
    assert float(binary_entropy(jnp.float32(30.0)) - expected_entropy_after(jnp.float32(30.0), jnp.float32(0.9))) < 1e-6


def test_greedy_moves_toward_uncertain_cells():
    params = SMALL  # planar4: +x, -x, +y, -y
    heights = jnp.full((12, 12), 8, jnp.int32)
    state = state_at(heights, (6, 6), params)
    # Everything with x <= 7 is already certain (no litter); the uncertain part lies at +x.
    belief = jnp.where(jnp.arange(12)[:, None] <= 7, -20.0, 0.0) * jnp.ones((1, 12))
    state = state.replace(belief=belief.astype(jnp.float32))
    gains = np.asarray(gains_of(state, params))
    assert np.argmax(gains) == PLUS_X
    assert gains[PLUS_X] > gains[MINUS_X]
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    actions = jax.jit(jax.vmap(lambda k: greedy_policy().act(k, None, state, (), params)[0]))(keys)
    assert np.all(np.asarray(actions) == PLUS_X)


def test_greedy_gain_is_the_sum_over_rays_at_the_next_pose():
    from mapping_jax.dynamics import apply_action
    from mapping_jax.sensor import cast_rays

    params = LARGE
    heights = random_heights(5)
    state = state_at(heights, (5, 5), params)
    belief = jnp.asarray(np.random.default_rng(0).normal(0, 2, (12, 12)), jnp.float32)
    state = state.replace(belief=belief)
    gains = np.asarray(gains_of(state, params))
    legal = np.asarray(legal_action_mask(state, params))
    rays_after = jax.jit(lambda a: cast_rays(heights, apply_action(state.position, state.rotation, a, params)[0],
                                             None, params))
    for action in range(params.n_actions):
        if not legal[action]:
            assert gains[action] == -np.inf
            continue
        hits = rays_after(action)
        total = 0.0
        for r in np.flatnonzero(np.asarray(hits.measured)):
            l = float(belief[tuple(np.asarray(hits.cell[r]))])
            c = float(hits.accuracy[r])
            total += float(binary_entropy(jnp.float32(l)) - expected_entropy_after(jnp.float32(l), jnp.float32(c)))
        assert gains[action] == pytest.approx(total, rel=1e-4)


def test_greedy_ties_are_broken_by_the_key():
    params = SMALL
    heights = jnp.full((12, 12), 8, jnp.int32)
    state = state_at(heights, (6, 6), params)  # symmetric: +y and -y tie, +x and -x tie
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    actions = np.asarray(jax.jit(jax.vmap(lambda k: greedy_policy().act(k, None, state, (), params)[0]))(keys))
    gains = np.asarray(gains_of(state, params))
    best = np.flatnonzero(gains >= gains.max() - 1e-6)
    assert len(best) >= 2
    assert set(actions.tolist()) == set(best.tolist())


# ---------------------------------------------------------------------------
# Oscillation breaker
# ---------------------------------------------------------------------------


def history_with(counts: dict[tuple[int, int], int], window: int = 22) -> jnp.ndarray:
    """A (window, 3) history holding each (x, y) the given number of times, the rest distinct or empty."""
    rows = [(x, y, 14) for (x, y), n in counts.items() for _ in range(n)]
    fillers = [(11, y, 14) for y in range(12)] + [(10, y, 14) for y in range(12)]
    rows += fillers[: window - len(rows) - 2]
    rows += [(-1, -1, -1)] * (window - len(rows))
    return jnp.asarray(rows, jnp.int32)


def test_oscillating_condition_is_exact():
    assert not bool(oscillating(history_with({(3, 3): 6})))  # visited 6 times = 5 revisits: not more than 5
    assert bool(oscillating(history_with({(3, 3): 7})))  # 6 revisits
    assert not bool(oscillating(history_with({(3, 3): 6, (3, 4): 6})))  # two-cell oscillation, 5 revisits each
    assert bool(oscillating(history_with({(3, 3): 4, (3, 4): 7})))
    empty = jnp.full((22, 3), -1, jnp.int32)
    assert not bool(oscillating(empty))  # empty rows (-1) never count


def test_oscillation_steps_on_a_path_is_the_breaker_condition_on_each_window():
    """`evaluation.oscillation_steps` (NumPy, for analysis) == `oscillating` on the env's window after each step."""
    from agents.evaluation import oscillation_steps

    rng = np.random.default_rng(0)
    steps = rng.integers(-1, 2, size=(3, 120, 2))  # lazy random walks on a 4 x 4 patch: they revisit a lot
    positions = np.concatenate([np.clip(np.cumsum(steps, axis=1), 0, 3), np.full((3, 120, 1), 14)], axis=-1)
    window = 22
    stuck = oscillation_steps(positions, window)
    check = jax.jit(jax.vmap(oscillating))
    for e in range(3):
        histories = np.full((120, window, 3), -1, np.int32)  # after t steps: positions t, t-1, ... (most recent first)
        for t in range(120):
            recent = positions[e, max(0, t - window + 1): t + 1][::-1]
            histories[t, : len(recent)] = recent
        np.testing.assert_array_equal(stuck[e], np.asarray(check(jnp.asarray(histories))))
    assert 0 < stuck.mean() < 1


def test_figure_13_draws_both_paths(tmp_path):
    from agents.plots import plot_oscillation

    rng = np.random.default_rng(1)
    walk = lambda: np.concatenate([np.clip(np.cumsum(rng.integers(-1, 2, (60, 2)), 0), 0, 7), np.full((60, 1), 14)], 1)
    heights, litter = rng.integers(0, 9, (8, 8)), rng.random((8, 8)) < 0.1
    out = plot_oscillation(heights, litter, {"without": walk(), "with": walk()}, 10, 40, tmp_path / "f13.png")
    assert out.stat().st_size > 5000


def constant_policy(action: int) -> Policy:
    return Policy(init=lambda k, s, p: jnp.zeros((), jnp.int32),
                  act=lambda k, o, s, c, p: (jnp.int32(action), c + 1), name="const")


def test_breaker_triggers_on_the_condition_and_releases():
    params = LARGE
    heights = jnp.full((12, 12), 5, jnp.int32)
    policy = with_breaker(constant_policy(PLUS_X))
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    act = jax.jit(jax.vmap(lambda k, state: policy.act(k, None, state, jnp.int32(0), params), in_axes=(0, None)))

    def actions_for(history):
        state = state_at(heights, (3, 3), params).replace(position_history=history)
        acts, carries = act(keys, state)
        assert np.all(np.asarray(carries) == 1)  # the wrapped policy's carry keeps evolving
        return np.asarray(acts)

    calm = actions_for(history_with({(3, 3): 6}))
    assert np.all(calm == PLUS_X)
    stuck = actions_for(history_with({(3, 3): 7}))
    assert len(set(stuck.tolist())) == params.n_actions  # random legal actions (all legal here)
    # Release: one step later the oldest of the seven visits has left the window.
    released = history_with({(3, 3): 7})
    released = jnp.concatenate([jnp.array([[4, 3, 14]], jnp.int32), released[:-1]])
    last_visits = np.flatnonzero(np.all(np.asarray(released) == [3, 3, 14], axis=1))
    released = released.at[last_visits[-1]].set(jnp.array([9, 9, 14]))
    assert np.all(actions_for(released) == PLUS_X)


def test_breaker_in_a_rollout_escapes_an_oscillation():
    params = SMALL
    heights = jnp.full((12, 12), 5, jnp.int32)
    # A policy that oscillates forever between two cells: +x on even steps, -x on odd ones.
    osc = Policy(init=lambda k, s, p: jnp.zeros((), jnp.int32),
                 act=lambda k, o, s, t, p: (jnp.where(t % 2 == 0, PLUS_X, MINUS_X).astype(jnp.int32), t + 1))
    state = state_at(heights, (5, 5), params)
    plain, _, _ = rollout(osc, state, params, 40)
    broken, _, _ = rollout(with_breaker(osc), state, params, 40)
    cells = lambda states: {tuple(np.asarray(s.position[:2])) for s in states}
    assert cells(plain) == {(5, 5), (6, 5)}
    assert len(cells(broken)) > 2
    # It only steps in after the condition held: the first 12 steps are the policy's own.
    assert cells(broken[:12]) == {(5, 5), (6, 5)}


# ---------------------------------------------------------------------------
# Q-network adapter
# ---------------------------------------------------------------------------


def test_greedy_legal_masks_and_argmaxes():
    q = jnp.array([5.0, 1.0, 3.0, 2.0])
    assert int(greedy_legal(q, jnp.array([True, True, True, True]))) == 0
    assert int(greedy_legal(q, jnp.array([False, True, True, True]))) == 2
    assert int(greedy_legal(q, jnp.array([False, True, False, False]))) == 1


def test_q_policy_never_illegal_and_argmax_otherwise():
    params = LARGE
    # A linear "network": q = obs-independent weights; the best action sits at index 1.
    weights = jnp.array([1.0, 9.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    apply_fn = lambda w, obs: jnp.broadcast_to(w, (obs.shape[0], w.shape[0])) + 0.0 * obs.sum()
    policy = q_policy(apply_fn, weights)
    heights = jnp.full((12, 12), 5, jnp.int32)
    free = state_at(heights, (5, 5), params)
    action, _ = policy.act(jax.random.PRNGKey(0), observe(free, params), free, (), params)
    assert int(action) == 1
    # At the x = 0 border -x and the two -x diagonals are illegal: argmax over the other actions.
    border = state_at(heights, (0, 5), params)
    legal = np.asarray(legal_action_mask(border, params))
    action, _ = policy.act(jax.random.PRNGKey(0), observe(border, params), border, (), params)
    assert legal[int(action)]
    assert int(action) == int(np.argmax(np.where(legal, np.asarray(weights), -np.inf)))
    # In a rollout on a rugged map the adapter never asks for an illegal action.
    rugged = random_heights(4).at[::2, 1::3].set(14).at[6, 6].set(3)
    states, actions, legal = rollout(policy, state_at(rugged, (6, 6), params), params, 30)
    assert np.all(legal[np.arange(len(actions)), actions])


def test_q_policy_weights_are_leaves():
    apply_fn = lambda w, obs: jnp.broadcast_to(w, (obs.shape[0], w.shape[0]))
    a, b = q_policy(apply_fn, jnp.zeros(4)), q_policy(apply_fn, jnp.ones(4))
    leaves_a, tree_a = jax.tree.flatten(a.act)
    leaves_b, tree_b = jax.tree.flatten(b.act)
    assert tree_a == tree_b  # same structure: jitted evaluation does not retrace
    assert len(leaves_a) == 1 and float(leaves_b[0].sum()) == 4.0
    # ... also behind the oscillation breaker.
    leaves_a, tree_a = jax.tree.flatten(with_breaker(a).act)
    leaves_b, tree_b = jax.tree.flatten(with_breaker(b).act)
    assert tree_a == tree_b and len(leaves_a) == 1
