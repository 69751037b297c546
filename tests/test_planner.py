"""The planner: depth prior, expected reward against brute force, legality, no peeking at the litter."""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.planner import expected_cell_reward, litter_prior, path_rewards, planner_policy, planner_scores
from agents.policies import MINUS_X, PLUS_X, builtin_policy
from mapping_jax.env import init_state, legal_action_mask, step
from mapping_jax.litter import litter_layers, place_litter
from mapping_jax.observation import observe
from mapping_jax.sensor import cast_rays
from mapping_jax.types import EnvParams

LARGE = EnvParams.large(grid_shape=(12, 12, 24), n_beams=5)
# Every ray has the same accuracy (no decay, equal C_l): then the planner's count-and-mean
# description of a cell's measurements is exact and a brute force must agree with it.
EQUAL_RAYS = EnvParams.large(grid_shape=(10, 10, 24), n_beams=3, ray_accuracy=(0.8, 0.8, 0.8), decay_psi=1.0)


def random_heights(seed: int, shape=(12, 12), lo: int = 3, hi: int = 13) -> jnp.ndarray:
    return jnp.asarray(np.random.default_rng(seed).integers(lo, hi + 1, shape), jnp.int32)


def state_at(heights, xy, params, litter=None):
    litter = jnp.zeros(heights.shape, bool) if litter is None else litter
    return init_state(heights, litter, jnp.array([xy[0], xy[1], params.altitude]), params)


# The planner jitted once per configuration and shared by the tests (eager planning compiles every op).


@functools.partial(jax.jit, static_argnames=("params", "horizon"))
def jit_init(key, state, params, horizon=2):
    return planner_policy(horizon).init(key, state, params)


@functools.partial(jax.jit, static_argnames=("params", "horizon"))
def jit_act(key, state, carry, params, horizon=2):
    return planner_policy(horizon).act(key, None, state, carry, params)[0]


@functools.partial(jax.jit, static_argnames=("params", "horizon"))
def jit_scores(state, carry, params, horizon=2):
    return planner_scores(state, carry, params, horizon, 0.9)


# ---------------------------------------------------------------------------
# Depth prior
# ---------------------------------------------------------------------------


def test_litter_prior_closed_form_two_layers():
    params = EnvParams.large(grid_shape=(20, 10, 24))
    heights = jnp.full((20, 10), 6, jnp.int32).at[:10].set(5)  # 100 cells in layer 0, 100 in layer 1
    prior = np.asarray(litter_prior(heights, params))
    # Layer 0 accepts 60 cells on average, all placed; the last 3 items come from layer 1's 43.
    np.testing.assert_allclose(prior[:10], 0.60, rtol=1e-6)
    np.testing.assert_allclose(prior[10:], 0.43 * 3 / 43, rtol=1e-5)
    assert prior.sum() == pytest.approx(63, rel=1e-5)


def test_litter_prior_too_few_accepted_cells():
    params = EnvParams.large(grid_shape=(10, 10, 24))
    flat = jnp.full((10, 10), 7, jnp.int32)  # one layer of 100 cells: 60 accepted, 3 more from the rest
    np.testing.assert_allclose(np.asarray(litter_prior(flat, params)), 0.63, rtol=1e-5)


def test_litter_prior_matches_the_placement_frequencies():
    params = LARGE
    heights = random_heights(3, lo=3, hi=9)
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    frequency = np.asarray(jax.jit(jax.vmap(lambda k: place_litter(k, heights, params)))(keys).mean(0))
    prior = np.asarray(litter_prior(heights, params))
    layers = np.asarray(litter_layers(heights))
    assert prior.sum() == pytest.approx(params.litter_count, rel=1e-5)
    for layer in np.unique(layers):
        at = layers == layer
        assert np.allclose(prior[at], prior[at][0])  # a function of the layer only
        assert abs(prior[at][0] - frequency[at].mean()) < 0.06, layer
    assert np.all(np.diff([prior[layers == k][0] for k in np.unique(layers)]) <= 1e-7)  # deeper: more litter


# ---------------------------------------------------------------------------
# Expected reward of one cell and of a path, against brute force
# ---------------------------------------------------------------------------


def brute_force_cell_reward(l, q, labelled, discovered, ratios, params):
    """Enumerate m and every measurement outcome; ratios: the log-ratios of the cell's measurements."""
    total = 0.0
    for m, p_m in ((1, q), (0, 1.0 - q)):
        for z in itertools.product((0, 1), repeat=len(ratios)):
            p, after = p_m, l
            for a, zi in zip(ratios, z):
                c = 1.0 / (1.0 + math.exp(-a))
                p *= c if zi == m else 1.0 - c
                after += a if zi == 1 else -a
            if not labelled and after >= params.litter_logodds:
                total += p / params.litter_divisor
            if not discovered and abs(after) >= params.discovered_logodds:
                total += p / params.entropy_divisor
    return total


@pytest.mark.parametrize("l", [0.0, 3.1, -2.3, 6.0, -8.0])
@pytest.mark.parametrize("n", [0, 1, 3, 6])
def test_expected_cell_reward_against_enumeration(l, n):
    params = LARGE
    a = 1.7
    for q, labelled, discovered in ((0.3, False, False), (0.9, False, True), (0.05, True, False)):
        got = float(expected_cell_reward(jnp.float32(l), jnp.float32(q), labelled, discovered,
                                         jnp.float32(n), jnp.float32(a), params))
        assert got == pytest.approx(brute_force_cell_reward(l, q, labelled, discovered, [a] * n, params), abs=2e-5)


def brute_force_path_reward(state, prior, positions, params):
    """Sum over cells of the exact reward distribution of all rays the poses cast (NumPy, per cell)."""
    size_y = params.grid_shape[1]
    ratios: dict[int, list[float]] = {}
    cast = jax.jit(lambda position: cast_rays(state.heights, position, None, params))
    for xy in positions:
        hits = jax.device_get(cast(jnp.array([xy[0], xy[1], params.altitude])))
        for r in np.flatnonzero(hits.measured):
            i, j = (int(v) for v in hits.cell[r])
            ratios.setdefault(i * size_y + j, []).append(float(hits.log_accuracy_ratio[r]))
    belief = np.asarray(state.belief, np.float64).reshape(-1)
    prior = np.asarray(prior, np.float64).reshape(-1)
    labelled, discovered = np.asarray(state.labelled).reshape(-1), np.asarray(state.discovered).reshape(-1)
    total = 0.0
    for cell, rs in ratios.items():
        q = 1.0 / (1.0 + math.exp(-(math.log(prior[cell] / (1 - prior[cell])) + belief[cell])))
        # Distribution of the summed increment given m, one ray at a time (exact for any accuracies).
        for m, p_m in ((1, q), (0, 1.0 - q)):
            dist = {0.0: p_m}
            for a in rs:
                c = 1.0 / (1.0 + math.exp(-a))
                new: dict[float, float] = {}
                for s, p in dist.items():
                    up, down = (c, 1 - c) if m == 1 else (1 - c, c)
                    new[round(s + a, 9)] = new.get(round(s + a, 9), 0.0) + p * up
                    new[round(s - a, 9)] = new.get(round(s - a, 9), 0.0) + p * down
                dist = new
            for s, p in dist.items():
                after = belief[cell] + s
                if not labelled[cell] and after >= params.litter_logodds:
                    total += p / params.litter_divisor
                if not discovered[cell] and abs(after) >= params.discovered_logodds:
                    total += p / params.entropy_divisor
    return total


def test_path_rewards_against_brute_force_on_a_tiny_map():
    params = EQUAL_RAYS
    rng = np.random.default_rng(0)
    heights = random_heights(7, shape=(10, 10), lo=5, hi=12)
    belief = jnp.asarray(rng.choice([0.0, 1.386, 2.773, 4.159, 5.545, -2.773, -6.931], (10, 10)), jnp.float32)
    state = state_at(heights, (4, 5), params).replace(
        belief=belief, labelled=jnp.asarray(rng.random((10, 10)) < 0.1), discovered=jnp.asarray(rng.random((10, 10)) < 0.1)
    )
    carry = jit_init(jax.random.PRNGKey(0), state, params)
    prior = 1.0 / (1.0 + np.exp(-np.asarray(carry.prior_logodds, np.float64)))
    paths = [[(1, 0)], [(0, 1)], [(1, 1), (2, 1)], [(1, 0), (0, 0)], [(0, -1), (-1, -2), (-2, -2)]]
    rewards = jax.jit(lambda offsets: path_rewards(state, carry, offsets, params))
    for offsets in paths:
        got = float(rewards(jnp.asarray([offsets], jnp.int32))[0])
        positions = [(4 + dx, 5 + dy) for dx, dy in offsets]
        want = brute_force_path_reward(state, prior, positions, params)
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5), offsets
    assert want > 0.01  # the paths do pay something
    # A path leaving the map is impossible.
    assert float(rewards(jnp.asarray([[(-5, 0)]], jnp.int32))[0]) == -np.inf


# ---------------------------------------------------------------------------
# Acting
# ---------------------------------------------------------------------------


def noisy_state(seed, xy=(5, 6), params=LARGE):
    state = state_at(random_heights(seed), xy, params)
    return state.replace(belief=jnp.asarray(np.random.default_rng(seed).normal(0, 3, (12, 12)), jnp.float32))


@pytest.mark.parametrize("horizon", [1, 2])
def test_planner_never_illegal(horizon):
    params = LARGE
    heights = random_heights(2).at[::3, ::2].set(14).at[6, 6].set(4)  # columns at the altitude block moves
    state = state_at(heights, (6, 6), params)
    key = jax.random.PRNGKey(1)
    carry = jit_init(key, state, params, horizon)
    env_step = jax.jit(lambda k, s, a: step(k, s, a, params)[1])
    illegal_seen = False
    for _ in range(30):
        key, k_act, k_env = jax.random.split(key, 3)
        legal = np.asarray(legal_action_mask(state, params))
        illegal_seen |= not legal.all()
        action = jit_act(k_act, state, carry, params, horizon)
        assert legal[int(action)]
        state = env_step(k_env, state, action)
    assert illegal_seen, "the test map should block some moves"


def test_planner_never_reads_the_litter_mask():
    params = LARGE
    state = noisy_state(1)
    carry = jit_init(jax.random.PRNGKey(0), state, params)
    other = state.replace(litter=jnp.asarray(np.random.default_rng(2).random((12, 12)) < 0.5))
    key = jax.random.PRNGKey(3)
    assert int(jit_act(key, state, carry, params)) == int(jit_act(key, other, carry, params))
    np.testing.assert_array_equal(np.asarray(jit_scores(state, carry, params)), np.asarray(jit_scores(other, carry, params)))
    jax.tree.map(np.testing.assert_array_equal, carry, jit_init(jax.random.PRNGKey(0), other, params))

    # Stronger: the litter mask is not an input of any operation of init or act.
    def uses_litter(fn):
        jaxpr = jax.make_jaxpr(fn)(state.litter).jaxpr
        litter_var = jaxpr.invars[0]
        return any(litter_var in eqn.invars for eqn in jaxpr.eqns) or litter_var in jaxpr.outvars

    policy = planner_policy()
    assert not uses_litter(lambda m: policy.init(key, state.replace(litter=m), params))
    assert not uses_litter(lambda m: policy.act(key, observe(state, params), state.replace(litter=m), carry, params))


def test_planner_jit_equals_no_jit_and_same_key_same_action():
    params = LARGE
    state = noisy_state(4, (6, 5))
    key = jax.random.PRNGKey(7)
    policy = planner_policy(horizon=1)  # the eager run compiles every op: keep it to one step
    carry = policy.init(key, state, params)
    jax.tree.map(np.testing.assert_array_equal, carry, jit_init(key, state, params, 1))
    eager = planner_scores(state, carry, params, 1, 0.9)
    np.testing.assert_allclose(np.asarray(eager), np.asarray(jit_scores(state, carry, params, 1)), rtol=1e-5)
    action = int(policy.act(key, None, state, carry, params)[0])
    assert action == int(jit_act(key, state, carry, params, 1)) == int(jit_act(key, state, carry, params, 1))


def test_planner_ties_are_broken_by_the_key():
    params = EnvParams.small(grid_shape=(12, 12, 24), n_beams=5)  # planar4
    state = state_at(jnp.full((12, 12), 8, jnp.int32), (6, 6), params)  # a symmetric flat map: +y ties -y
    carry = jit_init(jax.random.PRNGKey(0), state, params, 1)
    scores = np.asarray(jit_scores(state, carry, params, 1))
    best = set(np.flatnonzero(scores >= scores.max() - 1e-6).tolist())
    assert len(best) >= 2
    keys = jax.random.split(jax.random.PRNGKey(1), 32)
    actions = [int(jit_act(k, state, carry, params, 1)) for k in keys]
    assert set(actions) == best


def test_planner_heads_for_the_valley():
    params = EnvParams.large(grid_shape=(16, 16, 24), n_beams=5)
    heights = jnp.full((16, 16), 12, jnp.int32).at[12:, :].set(3)  # a deep trench at x >= 12, out of sonar reach
    for heights, xy, towards in ((heights, (5, 8), (PLUS_X, 4, 5)), (heights[::-1], (10, 8), (MINUS_X, 6, 7))):
        state = state_at(heights, xy, params)  # planar8: 4, 5 = +x+y, +x-y; 6, 7 = -x+y, -x-y
        carry = jit_init(jax.random.PRNGKey(0), state, params)
        assert int(jit_act(jax.random.PRNGKey(0), state, carry, params)) in towards


def test_planner_horizon_by_name(monkeypatch):
    import agents.planner

    made = []
    monkeypatch.setattr(agents.planner, "planner_policy", lambda *args: made.append(args) or planner_policy(*args))
    builtin_policy("planner:3", LARGE)
    builtin_policy("planner", LARGE)
    assert made == [(3,), ()]


def test_planner_by_name_and_bad_settings():
    params = LARGE
    assert builtin_policy("planner", params).name == "planner"
    assert builtin_policy("planner+breaker", params).name == "planner+breaker"
    assert builtin_policy("planner:3+breaker", params).name == "planner:3+breaker"
    for bad in ("planner:0", "planner:x", "planner:", "greedy:3"):
        with pytest.raises(ValueError, match="only the planner takes an option, its horizon"):
            builtin_policy(bad, params)
    with pytest.raises(ValueError, match="horizon"):
        planner_policy(horizon=0)
    with pytest.raises(ValueError, match="discount"):
        planner_policy(discount=1.0)
    full = EnvParams.large(grid_shape=(12, 12, 24), n_beams=5, action_set="full")
    with pytest.raises(ValueError, match="planar action set"):
        planner_policy().init(jax.random.PRNGKey(0), state_at(random_heights(0), (5, 5), full), full)


def test_expected_cell_reward_lumps_many_measurements_closely():
    from agents.planner import MAX_MEASUREMENTS

    params, a, n, q = LARGE, 1.5, MAX_MEASUREMENTS + 8, 0.3
    c = 1.0 / (1.0 + math.exp(-a))
    exact = 0.0  # binomial in closed form: K correct of n, l' = +-a (2K - n) from l = 0
    for k in range(n + 1):
        p = math.comb(n, k) * c**k * (1 - c) ** (n - k)
        e = a * (2 * k - n)
        exact += p * (q * (e >= params.litter_logodds) + (1 - q) * (-e >= params.litter_logodds)) / params.litter_divisor
        exact += p * (abs(e) >= params.discovered_logodds) / params.entropy_divisor
    got = float(expected_cell_reward(jnp.float32(0.0), jnp.float32(q), False, False, jnp.float32(n), jnp.float32(a), params))
    assert got == pytest.approx(exact, abs=0.03)


def test_planner_goes_to_the_last_unknown_patch_and_maps_it():
    params = EnvParams.large(grid_shape=(16, 16, 24), n_beams=5)
    heights = jnp.full((16, 16), 8, jnp.int32)
    patch = np.zeros((16, 16), bool)
    patch[11:14, 11:14] = True
    known = jnp.asarray(~patch)  # everything else is known to be empty (discovered, paid)
    state = state_at(heights, (3, 3), params).replace(
        belief=jnp.where(known, -20.0, 0.0).astype(jnp.float32), discovered=known
    )
    key = jax.random.PRNGKey(0)
    carry = jit_init(key, state, params)
    env_step = jax.jit(lambda k, s, a: step(k, s, a, params)[1])
    for _ in range(40):  # 8 moves to get there, then about 5 measurements of each cell
        key, k_act, k_env = jax.random.split(key, 3)
        state = env_step(k_env, state, jit_act(k_act, state, carry, params))
    assert np.all(np.asarray(state.discovered)[patch]), "the planner did not map the patch"
