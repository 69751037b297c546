"""The 2D coverage gridworld (mapping_jax.gridworld) and the env adapters of agents.envs."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.config import EnvConfig
from agents.envs import coverage_env, make_env, mapping_env
from mapping_jax import gridworld as gw

UP, DOWN, LEFT, RIGHT = range(4)
LAYOUT = gw.parse_layout("...\n.#.\n...")  # (3, 3), an obstacle in the middle


def test_visits_decay_entropy_by_80_percent_and_reward_is_entropy_removed():
    params = gw.GridParams(max_steps=10)
    state = gw.init_state(jnp.asarray(LAYOUT), jnp.array([0, 0]))
    assert float(gw.entropy(state, params).sum()) == pytest.approx(7 + 0.2)  # 8 free cells, the start visited
    step = jax.jit(gw.step, static_argnums=3)
    _, state, reward, terminated, truncated, info = step(jax.random.key(0), state, RIGHT, params)
    assert float(reward) == pytest.approx(0.8, rel=1e-5) and not bool(terminated | truncated)  # a fresh cell: 1 -> 0.2
    _, state, reward, *_ = step(jax.random.key(0), state, LEFT, params)
    assert float(reward) == pytest.approx(0.2 - 0.04, rel=1e-5)  # back to the start: 0.2 -> 0.04
    np.testing.assert_array_equal(np.asarray(state.visits), [[2, 1, 0], [0, 0, 0], [0, 0, 0]])
    assert float(info["coverage"]) == pytest.approx(1 - (6 + 0.2 + 0.2) / 8, rel=1e-5)  # after the first step
    obs = gw.observe(state, params)
    assert obs.shape == (3, 3, 3)
    np.testing.assert_array_equal(np.asarray(obs[..., 0]), LAYOUT.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(obs[..., 2]), [[1, 0, 0], [0, 0, 0], [0, 0, 0]])


def test_collisions_terminate_or_are_replaced():
    start = jnp.array([0, 1])
    legal = gw.legal_action_mask(gw.init_state(jnp.asarray(LAYOUT), start), gw.GridParams())
    np.testing.assert_array_equal(np.asarray(legal), [False, False, True, True])  # up: border, down: obstacle
    terminate = gw.GridParams(collision_mode="terminate")
    _, state, reward, terminated, _, info = gw.step(jax.random.key(0), gw.init_state(jnp.asarray(LAYOUT), start), DOWN, terminate)
    assert bool(terminated) and bool(info["collision"]) and float(reward) == -1.0
    np.testing.assert_array_equal(np.asarray(state.position), [0, 1])
    forbid = gw.GridParams(collision_mode="forbid")
    for seed in range(4):
        _, state, reward, terminated, _, info = gw.step(jax.random.key(seed), gw.init_state(jnp.asarray(LAYOUT), start), UP, forbid)
        assert not bool(terminated) and bool(info["collision"]) and int(info["action_taken"]) in (LEFT, RIGHT)
        assert float(reward) == pytest.approx(0.8, rel=1e-5)


def test_truncation_and_auto_reset():
    params = gw.GridParams(max_steps=2)
    bank = jnp.asarray(gw.layout_bank(("open", "tunnel")))
    _, state = gw.reset(jax.random.key(0), params, bank)
    assert not bool(state.obstacles[state.position[0], state.position[1]])
    for t in range(2):
        _, state, _, terminated, truncated, info = gw.step_auto_reset(jax.random.key(t), state, RIGHT, params, bank)
    assert bool(truncated) and not bool(terminated) and int(state.step) == 0
    assert int(info["final_state"].step) == 2


def test_layouts_and_random_generator():
    bank = gw.layout_bank()
    assert bank.shape == (len(gw.LAYOUTS), 12, 12) and not bank.all(axis=(1, 2)).any()
    tunnel = gw.parse_layout(gw.LAYOUTS["tunnel"])
    assert tunnel.mean() > 0.3  # long corridors between walls
    a = gw.random_layouts(jax.random.key(3), 5)
    np.testing.assert_array_equal(a, gw.random_layouts(jax.random.key(3), 5))  # same key, same layouts
    assert not np.array_equal(a, gw.random_layouts(jax.random.key(4), 5))
    assert a.shape == (5, 12, 12) and np.all(a.mean(axis=(1, 2)) >= 0.14) and not a[:, 6, 6].any()
    with pytest.raises(ValueError, match="unknown layout"):
        gw.layout_bank(("maze",))
    with pytest.raises(ValueError, match="equal length"):
        gw.parse_layout("..\n...")
    # The learner's env takes a layout as rows joined by '/' (`EnvConfig.layout`), e.g. from --set.
    _, state = coverage_env(EnvConfig(kind="coverage", layout=".../.#./...")).reset(jax.random.key(0))
    np.testing.assert_array_equal(state.obstacles, LAYOUT)
    with pytest.raises(ValueError, match="equal length"):
        coverage_env(EnvConfig(kind="coverage", layout="../..."))


def test_coverage_env_compact_state_rebuilds_the_observation_exactly():
    env = coverage_env(EnvConfig(kind="coverage", layout="random", max_steps=20))
    _, state = env.reset(jax.random.key(0))
    step = jax.jit(env.step)
    for t in range(8):
        _, state, *_ = step(jax.random.key(t), state, jnp.int32(t % 4))
    np.testing.assert_array_equal(np.asarray(env.expand(env.compact(state))), np.asarray(env.observe(state)))
    assert env.obs_shape == (12, 12, 3) and env.num_actions == 4


@pytest.mark.parametrize("dtype, atol", [("int8", 20.0 / 127), ("float16", 1e-2)])
def test_mapping_env_compact_state_rebuilds_the_observation(dtype, atol):
    from mapping_jax.env import step
    from mapping_jax.maps.bank import MapBank

    config = EnvConfig(preset="small", belief_dtype=dtype)
    params = config.params()
    lo, hi = params.height_range
    heights = np.random.default_rng(0).integers(lo, hi + 1, (2,) + params.grid_shape[:2])
    env = mapping_env(config, MapBank(jnp.asarray(heights, jnp.int32)))
    _, state = jax.jit(env.reset)(jax.random.key(0))
    step_one = jax.jit(lambda key, state, action: step(key, state, action, params)[1])
    for t in range(3):
        state = step_one(jax.random.key(t), state, jnp.int32(t))
    rebuilt, expected = map(np.asarray, jax.jit(lambda s: (env.expand(env.compact(s)), env.observe(s)))(state))
    np.testing.assert_array_equal(rebuilt[..., [0, 3, 4]], expected[..., [0, 3, 4]])  # heights and pose: exact
    np.testing.assert_allclose(rebuilt[..., 1:3], expected[..., 1:3], atol=atol)  # belief channels: quantised
    assert float(np.abs(expected[..., 1]).max()) > 0.1  # something was measured


@pytest.mark.parametrize("fraction", [0.5, 1.0])
def test_short_episodes_are_truncated_after_short_steps_with_the_given_probability(fraction):
    """`EnvConfig.short_steps`: each episode (drawn at its reset) lasts short_steps with probability short_fraction,
    else max_steps; the cut is a truncation, and the observation does not see the shifted step count."""
    config = EnvConfig(kind="coverage", layout="random", collision_free=True, max_steps=12, short_steps=3,
                       short_fraction=fraction)
    env = make_env(config)
    num_envs, steps = 128, 60
    obs, state = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), num_envs))

    def one(carry, key):
        state, length = carry
        action = jax.random.randint(key, (num_envs,), 0, env.num_actions)
        obs, state, _, terminated, truncated, info = jax.vmap(env.step)(jax.random.split(key, num_envs), state, action)
        done = terminated | truncated
        unshifted = jax.vmap(env.observe)(state.replace(step=jnp.zeros_like(state.step)))
        return (state, jnp.where(done, 0, length + 1)), (length + 1, done, terminated, state.step, obs, unshifted)

    keys = jax.random.split(jax.random.key(1), steps)
    _, (length, done, terminated, start, seen, unshifted) = jax.jit(
        lambda s: jax.lax.scan(one, (s, jnp.zeros(num_envs, jnp.int32)), keys))(state)
    lengths = np.asarray(length)[np.asarray(done)]
    assert not np.asarray(terminated).any() and lengths.size > 150
    assert set(lengths.tolist()) <= {3, 12}
    starts = np.asarray(start)[np.asarray(done)]  # a new episode's step count: 0 (long) or 12 - 3 (short)
    assert set(starts.tolist()) <= {0, 9} and abs(np.mean(starts == 9) - fraction) < 0.06, np.mean(starts == 9)
    np.testing.assert_array_equal(np.asarray(seen), np.asarray(unshifted))
    with pytest.raises(ValueError, match="short_steps must be < the training episode length 12"):
        EnvConfig(kind="coverage", max_steps=12, short_steps=12)
    with pytest.raises(ValueError, match="short_fraction must be in"):
        EnvConfig(short_steps=200, short_fraction=0.0)
