"""The gymnax Environment: equal to step_auto_reset under both step APIs, params swaps, wrappers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gymnax = pytest.importorskip("gymnax")  # in the dev extra; skipped only where it is not installed

from gymnax.environments import spaces  # noqa: E402
from gymnax.wrappers.purerl import LogWrapper  # noqa: E402

from mapping_jax import env as functional  # noqa: E402
from mapping_jax.gymnax_env import UnderwaterMapping, installed_step_api  # noqa: E402
from mapping_jax.maps.bank import MapBank  # noqa: E402
from mapping_jax.types import EnvParams  # noqa: E402
from conftest import random_bank  # noqa: E402

PARAMS = EnvParams.large(grid_shape=(10, 10, 24), n_beams=5, litter_count=10, max_steps=5)
STEP_INFO = ("litter_found", "false_positives", "entropy", "discovered", "labelled", "collision",
             "action_requested", "action_taken", "reward_litter", "reward_entropy")


@pytest.fixture(scope="module")
def maps():
    return random_bank(PARAMS, n=3)


def reference_rollout(maps, key, actions):
    """step_auto_reset, jitted, over `actions`: per-step (obs, state, reward, terminated, truncated, info)."""
    reset = jax.jit(lambda k: functional.reset(k, PARAMS, maps))
    step = jax.jit(lambda k, s, a: functional.step_auto_reset(k, s, a, PARAMS, maps))
    key, sub = jax.random.split(key)
    obs, state = reset(sub)
    out = []
    for action in actions:
        key, sub = jax.random.split(key)
        obs, state, reward, terminated, truncated, info = step(sub, state, action)
        out.append((obs, state, reward, terminated, truncated, info))
    return out


@pytest.mark.parametrize("api", ["five", "six"])
def test_rollout_equals_step_auto_reset(maps, api):
    env = UnderwaterMapping(PARAMS, maps, step_api=api)
    env_params = env.default_params
    actions = np.random.default_rng(0).integers(PARAMS.n_actions, size=12)  # crosses two time-outs (5 steps)
    key = jax.random.key(3)
    expected = reference_rollout(maps, key, actions)
    key, sub = jax.random.split(key)
    obs, state = env.reset(sub, env_params)
    dones = 0
    for action, (ref_obs, ref_state, ref_reward, ref_term, ref_trunc, ref_info) in zip(actions, expected):
        key, sub = jax.random.split(key)
        out = env.step(sub, state, action, env_params)
        if api == "five":
            obs, state, reward, done, info = out
            assert bool(done) == bool(ref_term | ref_trunc)
        else:
            obs, state, reward, terminated, truncated, info = out
            assert (bool(terminated), bool(truncated)) == (bool(ref_term), bool(ref_trunc))
        assert (bool(info["terminated"]), bool(info["truncated"])) == (bool(ref_term), bool(ref_trunc))
        assert float(info["discount"]) == (0.0 if ref_term else 1.0)
        np.testing.assert_array_equal(obs, ref_obs)
        jax.tree.map(np.testing.assert_array_equal, state, ref_state)
        assert float(reward) == float(ref_reward)
        for k in STEP_INFO:
            np.testing.assert_array_equal(info[k], ref_info[k])
        np.testing.assert_array_equal(info["final_observation"], ref_info["final_observation"])
        np.testing.assert_array_equal(info["legal_action_mask"], functional.legal_action_mask(state, PARAMS))
        dones += bool(ref_term | ref_trunc)
    assert dones == 2


def test_spaces_and_defaults(maps):
    env = UnderwaterMapping(PARAMS, maps)
    assert env.step_api == installed_step_api() == "six"  # gymnax 1.x is installed
    assert isinstance(env.action_space(), spaces.Discrete) and env.action_space().n == env.num_actions == 8
    box = env.observation_space(env.default_params)
    assert isinstance(box, spaces.Box) and box.shape == PARAMS.obs_shape == (12, 12, 5)
    obs, state = env.reset(jax.random.key(0))  # params=None: default_params
    assert obs.dtype == jnp.float32 and bool(box.contains(obs))
    assert bool(env.action_space().contains(env.action_space().sample(jax.random.key(1))))
    assert int(env.default_params.max_steps_in_episode) == PARAMS.max_steps
    hash(env)  # static jit argument
    with pytest.raises(ValueError, match="step_api"):
        UnderwaterMapping(PARAMS, maps, step_api="seven")
    with pytest.raises(ValueError, match="grid"):
        UnderwaterMapping(EnvParams.large(), maps)  # 10 x 10 maps, 32 x 32 grid


def test_default_maps_are_the_training_split():
    from mapping_jax.maps import shipped_split

    params = EnvParams.large()
    train, val = shipped_split(params)
    env = UnderwaterMapping(params)
    np.testing.assert_array_equal(env.default_params.maps.ids, train.ids)
    assert not set(np.asarray(train.ids).tolist()) & set(np.asarray(val.ids).tolist())


def test_params_swap_changes_maps_and_horizon(maps):
    env = UnderwaterMapping(PARAMS, maps)
    other = random_bank(PARAMS, n=1, seed=9)
    swapped = env.default_params.replace(maps=other, max_steps_in_episode=jnp.int32(2))
    _, state = env.reset(jax.random.key(0), swapped)
    heights = {tuple(np.asarray(h).ravel()) for h in (functional.reset(jax.random.key(0), PARAMS, other)[1].heights,)}
    assert tuple(np.asarray(state.heights).ravel()) in heights  # the swapped bank's map
    truncated = []
    for t in range(4):  # horizon 2: the 2nd step truncates, and the 4th (after the auto-reset)
        _, state, _, _, trunc, _ = env.step(jax.random.key(t), state, 0, swapped)
        truncated.append(bool(trunc))
    assert truncated == [False, True, False, True]


def test_swapped_in_maps_out_of_range_are_refused(maps):
    """params.replace(maps=...) with heights at the flight altitude: a ValueError naming it, at reset and step."""
    env = UnderwaterMapping(PARAMS, maps)
    bad = env.default_params.replace(maps=MapBank(jnp.full((1, 10, 10), PARAMS.altitude, jnp.int32)))
    _, state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="map heights span"):
        env.reset(jax.random.key(0), bad)
    with pytest.raises(ValueError, match="map heights span"):
        env.step(jax.random.key(0), state, 0, bad)
    with pytest.raises(ValueError, match="maps are"):
        UnderwaterMapping(PARAMS, random_bank(EnvParams.large(), n=1))  # a 32 x 32 bank for a 10 x 10 grid


def test_vmap_and_gymnax_log_wrapper(maps):
    env = LogWrapper(UnderwaterMapping(PARAMS, maps))
    env_params = env.default_params
    keys = jax.random.split(jax.random.key(0), 4)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
    assert obs.shape == (4,) + PARAMS.obs_shape
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def body(state, key):
        obs, state, reward, terminated, truncated, info = step(jax.random.split(key, 4), state, jnp.zeros(4, jnp.int32), env_params)
        return state, (reward, info["returned_episode"], info["returned_episode_lengths"], info["returned_episode_returns"])

    _, (rewards, ended, lengths, returns) = jax.lax.scan(body, state, jax.random.split(jax.random.key(1), 7))
    assert bool(ended[4].all()) and not bool(ended[:4].any())  # episodes of 5 steps
    np.testing.assert_array_equal(lengths[4], 5)
    np.testing.assert_allclose(returns[4], rewards[:5].sum(axis=0), rtol=1e-6)
