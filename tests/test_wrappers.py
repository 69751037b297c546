"""Gymnasium wrappers: check_env, registration, and equality with the functional API."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import mapping_jax.wrappers as wrappers  # registers the id
from mapping_jax.env import reset, step
from mapping_jax.maps import MapBank
from mapping_jax.types import EnvParams

OPTIONS = dict(preset="large", grid_shape=(10, 10, 24), n_beams=5, litter_count=10, max_steps=6)


@pytest.fixture(scope="module")
def maps() -> MapBank:
    return MapBank(jnp.asarray(np.random.default_rng(0).integers(3, 14, (4, 10, 10))))


def test_check_env_passes(maps):
    # made through the registry, so that the env has a spec and check_env also tries the other render modes
    env = gymnasium.make(wrappers.ENV_ID, maps=maps, render_mode="rgb_array", **OPTIONS).unwrapped
    check_env(env, skip_render_check=False)
    assert env.observation_space.shape == env.params.obs_shape == (12, 12, 5)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.n == 8


def test_make_with_presets():
    env = gymnasium.make(wrappers.ENV_ID, preset="small")
    assert env.unwrapped.params == EnvParams.small()
    assert env.action_space.n == 4 and env.observation_space.shape == (29, 29, 5)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert gymnasium.make(wrappers.ENV_ID).unwrapped.params == EnvParams.large()


def test_rollout_matches_functional_api(maps):
    env = wrappers.UnderwaterMappingEnv(maps=maps, **OPTIONS)
    params = env.params
    # The functional API, jitted as a user would run it (eager op-by-op execution
    # rounds the height channel differently in the last bit).
    reset_fn = jax.jit(lambda k: reset(k, params, maps))
    step_fn = jax.jit(lambda k, s, a: step(k, s, a, params))
    rng = np.random.default_rng(0)
    seed = 7
    obs, _ = env.reset(seed=seed)
    key = jax.random.PRNGKey(seed)
    key, sub = jax.random.split(key)
    ref_obs, state = reset_fn(sub)
    np.testing.assert_array_equal(obs, np.asarray(ref_obs))
    for t in range(10):  # crosses one truncation at max_steps = 6, then reset() continues the chain
        action = int(rng.integers(params.n_actions))
        obs, reward, terminated, truncated, info = env.step(action)
        key, sub = jax.random.split(key)
        ref_obs, state, ref_reward, ref_term, ref_trunc, ref_info = step_fn(sub, state, action)
        np.testing.assert_array_equal(obs, np.asarray(ref_obs))
        assert reward == float(ref_reward)
        assert (terminated, truncated) == (bool(ref_term), bool(ref_trunc))
        assert info["litter_found"] == int(ref_info["litter_found"])
        if terminated or truncated:
            assert t == params.max_steps - 1
            obs, _ = env.reset()
            key, sub = jax.random.split(key)
            ref_obs, state = reset_fn(sub)
            np.testing.assert_array_equal(obs, np.asarray(ref_obs))


def assert_same_obs(vector_obs, single_obs):
    """The vector env and the single envs are separate XLA programs: their observations agree to rounding
    (bit for bit at XLA's optimisation level 1, up to 6e-8 apart at the suite's level 0)."""
    np.testing.assert_allclose(vector_obs, single_obs, rtol=0, atol=1e-6)


def test_vector_env_equals_single_envs_with_same_step_autoreset(maps):
    num_envs, seed = 3, 5
    envs = gymnasium.make_vec(wrappers.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point",
                              autoreset_mode=AutoresetMode.SAME_STEP, maps=maps, **OPTIONS)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert envs.single_observation_space.shape == (12, 12, 5)
    singles = [wrappers.UnderwaterMappingEnv(maps=maps, **OPTIONS) for _ in range(num_envs)]
    obs, _ = envs.reset(seed=seed)
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    assert_same_obs(obs, np.stack(single_obs))
    rng = np.random.default_rng(1)
    resets = 0
    for _ in range(9):
        actions = rng.integers(8, size=num_envs)
        obs, rewards, terminated, truncated, info = envs.step(actions)
        assert envs.observation_space.contains(obs)
        for i, env in enumerate(singles):
            o, r, term, trunc, _ = env.step(int(actions[i]))
            assert rewards[i] == pytest.approx(r) and terminated[i] == term and truncated[i] == trunc
            if term or trunc:
                resets += 1
                assert info["_final_obs"][i]
                assert_same_obs(info["final_obs"][i], o)  # last obs of the finished episode
                o, _ = env.reset()  # SAME_STEP: the vector env already returns the new episode's obs
            assert_same_obs(obs[i], o)
    assert resets == num_envs  # every env truncated once at step 6
    envs.close()


@pytest.mark.parametrize("action", [99, -1, 8, 3.7, np.float32(2.0), "3", [1, 2]])
def test_step_rejects_actions_outside_the_space(maps, action):
    env = wrappers.UnderwaterMappingEnv(maps=maps, **OPTIONS)
    env.reset(seed=0)
    before = env.state
    with pytest.raises(ValueError, match=r"Discrete\(8\)"):
        env.step(action)
    assert env.state is before  # nothing happened
    env.step(np.int64(7))  # in the space: accepted


def test_vector_step_rejects_actions_outside_the_space(maps):
    envs = wrappers.UnderwaterMappingVectorEnv(num_envs=3, maps=maps, **OPTIONS)
    envs.reset(seed=0)
    for actions in ([0, 1, 99], [0, -1, 2], np.array([0.0, 1.0, 2.0]), [0, 1]):
        with pytest.raises(ValueError, match=r"Discrete\(8\)"):
            envs.step(actions)
    envs.step(np.array([0, 1, 7]))


@pytest.mark.parametrize("low, high", [(15, 22), (-3, 10)])
def test_envs_reject_maps_out_of_the_height_range(low, high):
    heights = np.random.default_rng(0).integers(low, high + 1, (2, 10, 10))
    heights[0, 0, :2] = low, high
    bad = MapBank(jnp.asarray(heights, jnp.int32))
    message = rf"map heights span {low}\.\.{high} but must lie in 0\.\.13"
    with pytest.raises(ValueError, match=message):
        wrappers.UnderwaterMappingEnv(maps=bad, **OPTIONS)
    with pytest.raises(ValueError, match=message):
        wrappers.UnderwaterMappingVectorEnv(num_envs=2, maps=bad, **OPTIONS)
    with pytest.raises(ValueError, match="maps are"):
        wrappers.UnderwaterMappingEnv(maps=MapBank(jnp.full((1, 12, 12), 5, jnp.int32)), **OPTIONS)


def test_envs_of_one_configuration_share_their_compiled_programs(maps):
    """The wrappers jit reset and step once at module level: a second env of the same params and map shapes
    (other maps) compiles nothing new."""
    def run(single, vector):
        single.reset(seed=0)
        single.step(1)
        vector.reset(seed=0)
        vector.step(np.array([1, 2]))
        return [f._cache_size() for f in (wrappers._reset, wrappers._step, wrappers._vector_reset,
                                          wrappers._vector_step)]

    other = MapBank(jnp.asarray(np.random.default_rng(1).integers(3, 14, (4, 10, 10))))
    first = run(wrappers.UnderwaterMappingEnv(maps=maps, **OPTIONS),
                wrappers.UnderwaterMappingVectorEnv(num_envs=2, maps=maps, **OPTIONS))
    assert min(first) >= 1  # the envs ran these programs
    assert run(wrappers.UnderwaterMappingEnv(maps=other, **OPTIONS),
               wrappers.UnderwaterMappingVectorEnv(num_envs=2, maps=other, **OPTIONS)) == first


def test_vector_env_equals_single_envs_with_next_step_autoreset(maps):
    num_envs, seed = 2, 3
    envs = gymnasium.make_vec(wrappers.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point",
                              maps=maps, **OPTIONS)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP  # the default
    singles = [wrappers.UnderwaterMappingEnv(maps=maps, **OPTIONS) for _ in range(num_envs)]
    obs, _ = envs.reset(seed=seed)
    assert_same_obs(obs, np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]))
    rng = np.random.default_rng(2)
    done = np.zeros(num_envs, bool)
    resets = 0
    for t in range(15):  # episodes of 6 steps, each followed by one reset call: two resets per env
        actions = rng.integers(8, size=num_envs)
        obs, rewards, terminated, truncated, info = envs.step(actions)
        for i, env in enumerate(singles):
            if done[i]:  # NEXT_STEP: this call reset env i, ignoring its action
                o, _ = env.reset()
                r, term, trunc = 0.0, False, False
                resets += 1
                assert not info["_litter_found"][i]
            else:
                o, r, term, trunc, step_info = env.step(int(actions[i]))
                assert info["_litter_found"][i] and info["litter_found"][i] == step_info["litter_found"]
            assert_same_obs(obs[i], o)
            assert rewards[i] == pytest.approx(r) and (terminated[i], truncated[i]) == (term, trunc)
        done = terminated | truncated
    assert resets == 2 * num_envs
    assert "final_obs" not in info
    with pytest.raises(ValueError, match="autoreset_mode"):
        wrappers.UnderwaterMappingVectorEnv(num_envs=1, maps=maps, autoreset_mode=AutoresetMode.DISABLED, **OPTIONS)
    envs.close()


# gymnasium's own warnings when DtypeObservation casts our float32 Box to float64 and RescaleObservation back
@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning",
                            "ignore:.*Box (low|high)'s precision lowered:UserWarning")
def test_gymnasium_vector_wrappers_work(maps):
    from gymnasium.wrappers import vector as vw

    options = {**OPTIONS, "max_steps": 4}
    envs = vw.RecordEpisodeStatistics(
        wrappers.UnderwaterMappingVectorEnv(num_envs=2, maps=maps, **options), buffer_length=10
    )
    envs.reset(seed=0)
    returns, episode_returns = np.zeros(2), []
    for t in range(10):  # steps 0..3 one episode, step 4 the reset, steps 5..8 the next episode
        _, rewards, terminated, truncated, info = envs.step(np.zeros(2, int))
        returns += rewards
        if "episode" in info:
            assert t in (3, 8) and info["_episode"].all()
            np.testing.assert_array_equal(info["episode"]["l"], [4, 4])
            np.testing.assert_allclose(info["episode"]["r"], returns)
            episode_returns.append(returns.copy())
            returns[:] = 0
    assert len(episode_returns) == 2 and list(envs.length_queue) == [4, 4, 4, 4]

    box = wrappers.UnderwaterMappingVectorEnv(num_envs=2, maps=maps, **options)
    transformed = [
        vw.NormalizeObservation(box),
        vw.FlattenObservation(box),
        vw.DtypeObservation(box, np.float64),
        vw.RescaleObservation(box, 0.0, 1.0),
        vw.TransformObservation(box, lambda o: 2 * o),
    ]
    shapes = [(2, 12, 12, 5), (2, 720), (2, 12, 12, 5), (2, 12, 12, 5), (2, 12, 12, 5)]
    for env, shape in zip(transformed, shapes):
        obs, _ = env.reset(seed=1)
        for _ in range(5):  # across the end of an episode and the reset call
            obs, *_ = env.step(np.zeros(2, int))
        assert obs.shape == shape
    raw, _ = box.reset(seed=1)
    np.testing.assert_allclose(transformed[3].reset(seed=1)[0], (raw + 1) / 2, atol=1e-6)
    assert transformed[2].reset(seed=1)[0].dtype == np.float64
