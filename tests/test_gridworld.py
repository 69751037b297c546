"""The 2D coverage gridworld (mapping_jax.gridworld) and the env adapters of agents.envs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.config import EnvConfig
from agents.envs import coverage_env, mapping_env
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
