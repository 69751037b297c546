"""The environment step: legality, collision modes, rewards, observation, jit/vmap, reference."""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import flat_heights, random_bank
from mapping_jax import env
from mapping_jax.reference import reference_step
from mapping_jax.sensor import binary_entropy
from mapping_jax.types import EnvParams, StepNoise

step = jax.jit(env.step, static_argnums=3)
step_with_noise = jax.jit(env.step_with_noise, static_argnums=3)
reset = jax.jit(env.reset, static_argnums=1)
legal_mask = jax.jit(env.legal_action_mask, static_argnums=1)
observe = jax.jit(env.observe, static_argnums=1)


def state_at(params, heights, position, litter=None):
    litter = jnp.zeros(heights.shape, bool) if litter is None else litter
    return env.init_state(heights, litter, jnp.asarray(position), params)


def rollout(key, state, params, n):
    """n random-action steps in a Python loop; returns the list of (state, reward, info)."""
    out = []
    for _ in range(n):
        key, k_action, k_step = jax.random.split(key, 3)
        action = jax.random.randint(k_action, (), 0, params.n_actions)
        _, state, reward, terminated, _, info = step(k_step, state, action, params)
        out.append((state, reward, info))
        if bool(terminated):
            break
    return out


# ---- configuration -------------------------------------------------------------------------------


def test_presets_match_the_paper():
    small, large = EnvParams.small(), EnvParams.large()
    assert (small.grid_shape, small.n_rays, small.n_actions, small.max_steps) == ((27, 27, 24), 75, 4, 800)
    assert (large.grid_shape, large.n_rays, large.n_actions, large.max_steps) == ((32, 32, 24), 45, 8, 400)
    assert small.ray_accuracy == (0.83, 0.9, 0.95, 0.9, 0.83) and large.ray_accuracy == (0.9, 0.95, 0.9)
    assert small.obs_shape == (29, 29, 5) and hash(large) == hash(EnvParams.large())


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(n_beams=4), "n_beams must be odd"),
        (dict(ray_accuracy=(0.9, 0.9)), "odd number of rays"),
        (dict(ray_accuracy=(0.4, 0.9, 0.4)), "ray_accuracy values"),
        (dict(altitude=30), "altitude"),
        (dict(action_set="hex"), "action_set"),
        (dict(collision_mode="bounce"), "collision_mode"),
        (dict(litter_count=5000), "litter_count"),
        (dict(grid_shape=(1, 32, 24)), "grid_shape"),
        (dict(entropy_threshold=0.9), "entropy_threshold"),
        (dict(entropy_divisor=0.0), "entropy_divisor must be"),
        # issue 11: types and ranges that used to fail later, deep inside JAX, or not at all
        (dict(grid_shape=(32, 32)), "grid_shape must be three integer sizes"),
        (dict(grid_shape=(32.5, 32, 24)), "grid_shape must be three integer sizes"),
        (dict(grid_shape=(4096, 4096, 24)), r"grid_shape must be three integer sizes \(X, Y, Z\) in 2\.\.256"),
        (dict(n_beams=3.5), "n_beams must be an integer"),
        (dict(n_beams=True), "n_beams must be an integer"),
        (dict(litter_layer_probability=()), "litter_layer_probability must be a non-empty tuple"),
        (dict(litter_layer_probability=(0.5, math.nan)), "litter_layer_probability values"),
        (dict(opening_deg=math.nan), r"opening_deg must be a number in \(0, 180\)"),
        (dict(opening_deg=-5.0), "opening_deg must be"),
        (dict(fan_deg=-82.0), "fan_deg must be"),
        (dict(fan_deg=0.0), "fan_deg must be"),
        (dict(fan_deg=720.0), "fan_deg must be"),
        (dict(fan_deg="wide"), "fan_deg must be"),
        (dict(collision_penalty=5.0), "collision_penalty must be"),
        (dict(collision_penalty=math.nan), "collision_penalty must be"),
        (dict(max_steps=10.5), "max_steps must be an integer"),
        (dict(decay_psi=math.nan), "decay_psi must be"),
        (dict(sensor_range=2.5), "sensor_range must be an integer"),
        (dict(altitude=14.0), "altitude must be an integer"),
        (dict(ray_accuracy=0.9), "ray_accuracy must be a non-empty tuple"),
        (dict(start=["centre"]), "start must be"),
        (dict(belief_threshold=math.nan), "belief_threshold must be"),
    ],
)
def test_impossible_configs_raise_clear_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        EnvParams.large(**overrides)
    with pytest.raises(ValueError, match="unknown preset"):
        EnvParams.preset("medium")


def test_every_bad_field_is_named_in_one_error():
    with pytest.raises(ValueError) as info:
        EnvParams.large(n_beams=3.5, fan_deg=720.0, collision_penalty=5.0, max_steps=0)
    text = str(info.value)
    assert all(name in text for name in ("n_beams", "fan_deg", "collision_penalty", "max_steps"))


def test_sequences_become_tuples_so_params_stay_hashable():
    params = EnvParams.large(grid_shape=[16, 16, 24], ray_accuracy=np.array([0.9, 0.95, 0.9]))
    assert params == EnvParams.large(grid_shape=(16, 16, 24)) and isinstance(params.grid_shape, tuple)
    hash(params)
    assert jax.jit(lambda p: p.grid_shape[0], static_argnums=0)(params) == 16


# ---- legality and collisions ----------------------------------------------------------------------


def test_legality_at_borders_and_walls(large):
    heights = flat_heights(large, 5)
    corner = state_at(large, heights, [0, 0, 14])
    # planar8: +x, -x, +y, -y, +x+y, +x-y, -x+y, -x-y
    np.testing.assert_array_equal(legal_mask(corner, large), [1, 0, 1, 0, 1, 0, 0, 0])
    far = state_at(large, heights, [31, 31, 14])
    np.testing.assert_array_equal(legal_mask(far, large), [0, 1, 0, 1, 0, 0, 0, 1])
    wall = heights.at[11, 10].set(14).at[9, 11].set(20)  # 14 = the agent's altitude: into the seafloor
    middle = state_at(large, wall, [10, 10, 14])
    np.testing.assert_array_equal(legal_mask(middle, large), [0, 1, 1, 1, 1, 1, 0, 1])


def test_legality_uses_the_rotated_frame():
    params = EnvParams.large(action_set="full")
    state = state_at(params, flat_heights(params, 5), [0, 5, 14])
    assert not bool(legal_mask(state, params)[1])  # backward (-x) leaves the area
    turned = state.replace(rotation=jnp.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], jnp.int32))  # yaw +90
    # In the turned frame, agent -x is world -y (legal) and agent +y is world -x (illegal).
    mask = legal_mask(turned, params)
    assert bool(mask[1]) and not bool(mask[2])
    noise = env.draw_noise(jax.random.key(0), params)
    _, moved, *_ = step_with_noise(turned, 1, noise, params)
    np.testing.assert_array_equal(moved.position, [0, 4, 14])


def test_terminate_mode_ends_with_penalty_and_no_change(large):
    params = dataclasses.replace(large, collision_mode="terminate")
    state = state_at(params, flat_heights(params, 5), [0, 0, 14])
    _, after, reward, terminated, truncated, info = step(jax.random.key(0), state, 1, params)
    assert bool(terminated) and not bool(truncated) and float(reward) == -1.0
    assert bool(info["collision"])
    np.testing.assert_array_equal(after.position, state.position)
    np.testing.assert_array_equal(after.belief, state.belief)


def test_forbid_mode_takes_a_uniform_random_legal_action(large):
    state = state_at(large, flat_heights(large, 5), [0, 0, 14])  # legal: 0, 2, 4
    taken = []
    for i in range(300):
        _, after, reward, terminated, _, info = step(jax.random.key(i), state, 1, large)
        assert not bool(terminated) and bool(info["collision"]) and int(info["action_requested"]) == 1
        taken.append(int(info["action_taken"]))
        assert float(reward) >= 0.0
    counts = np.bincount(taken, minlength=8)
    assert set(np.flatnonzero(counts)) == {0, 2, 4} and counts.min(initial=300, where=counts > 0) > 70
    _, _, _, _, _, info = step(jax.random.key(0), state, 0, large)
    assert not bool(info["collision"]) and int(info["action_taken"]) == 0


def test_pick_legal_is_uniform_and_handles_no_legal_action():
    legal = jnp.array([False, True, False, True, True])
    picks = [int(env.pick_legal(legal, jnp.float32(u))) for u in np.linspace(0, 0.999, 30)]
    assert set(picks) == {1, 3, 4} and picks == sorted(picks)
    assert int(env.pick_legal(jnp.zeros(4, bool), jnp.float32(0.3))) == -1


# ---- sensing, rewards and counters ------------------------------------------------------------------


def test_rewards_pay_each_cell_once_and_counters_match_the_grids(large):
    bank = random_bank(large, seed=3)
    _, state = reset(jax.random.key(1), large, bank)
    paid_litter = paid_entropy = 0.0
    previous = state
    for state, reward, info in rollout(jax.random.key(2), state, large, 150):
        paid_litter += float(info["reward_litter"]) * large.litter_divisor
        paid_entropy += float(info["reward_entropy"]) * large.entropy_divisor
        assert np.all(np.asarray(state.labelled) >= np.asarray(previous.labelled))  # sets only grow
        assert np.all(np.asarray(state.discovered) >= np.asarray(previous.discovered))
        assert float(reward) == pytest.approx(float(info["reward_litter"] + info["reward_entropy"]))
        previous = state
    assert paid_litter == int(state.n_labelled) == int(state.labelled.sum()) > 0
    assert paid_entropy == pytest.approx(int(state.n_discovered)) and int(state.n_discovered) == int(state.discovered.sum()) > 0
    certain = np.asarray(state.belief) >= large.litter_logodds
    litter = np.asarray(state.litter)
    assert int(state.n_found) == (certain & litter).sum() and int(state.n_false) == (certain & ~litter).sum()
    assert float(state.entropy_sum) == pytest.approx(float(binary_entropy(state.belief).sum()), rel=1e-4)
    probability = np.asarray(jax.nn.sigmoid(state.belief))
    assert np.all((probability >= 0) & (probability <= 1)) and np.all(np.isfinite(state.belief))


def test_a_labelled_cell_is_never_paid_again(large):
    """Trap from the reference simulator: a cell that falls below threshold and rises again."""
    heights = flat_heights(large, 5)
    litter = jnp.ones(heights.shape, bool)
    state = state_at(large, heights, [16, 16, 14], litter)
    centre_cell = (17, 16)  # after moving +x, the centre ray measures the cell below the agent
    below = float(large.litter_logodds) - 0.01
    state = state.replace(
        belief=state.belief.at[centre_cell].set(below),
        labelled=state.labelled.at[centre_cell].set(True),
        n_labelled=jnp.int32(1),
    )
    correct = StepNoise(sensor_uniform=jnp.zeros((15, 3)), fallback_uniform=jnp.float32(0))  # every ray correct
    _, after, reward, _, _, info = step_with_noise(state, 0, correct, large)
    assert float(after.belief[centre_cell]) >= large.litter_logodds  # back above the threshold ...
    assert bool(after.labelled[centre_cell])
    newly = int(after.n_labelled) - 1
    assert float(info["reward_litter"]) == pytest.approx(newly / large.litter_divisor)  # ... but not paid again
    assert newly == int(after.labelled.sum()) - 1


def test_reward_closed_form_on_a_flat_floor(large):
    """All rays correct over litter everywhere: paid cells are exactly those pushed past log 999."""
    heights = flat_heights(large, 10)
    litter = jnp.ones(heights.shape, bool)
    state = state_at(large, heights, [16, 16, 14], litter)
    noise = StepNoise(sensor_uniform=jnp.zeros((15, 3)), fallback_uniform=jnp.float32(0))
    total = 0.0
    for _ in range(3):
        _, state, reward, _, _, info = step_with_noise(state, 2, noise, large)
        total += float(reward)
    expected = (np.asarray(state.belief) >= math.log(999)).sum() / 1.0 + (
        np.abs(np.asarray(state.belief)) >= large.discovered_logodds
    ).sum() / 25.0
    assert total == pytest.approx(expected)
    assert int(state.n_found) == (np.asarray(state.belief) >= math.log(999)).sum() > 0


def test_entropy_term_can_be_switched_off(large):
    params = dataclasses.replace(large, entropy_divisor=math.inf)
    bank = random_bank(params)
    _, state = reset(jax.random.key(0), params, bank)
    results = rollout(jax.random.key(1), state, params, 60)
    assert all(float(info["reward_entropy"]) == 0.0 for _, _, info in results)
    assert int(results[-1][0].n_discovered) > 0


def test_truncation_is_not_termination():
    params = EnvParams.large(max_steps=5)
    _, state = reset(jax.random.key(0), params, random_bank(params))
    flags = []
    for i in range(5):
        _, state, _, terminated, truncated, _ = step(jax.random.key(i), state, 0, params)
        flags.append((bool(terminated), bool(truncated)))
    assert flags == [(False, False)] * 4 + [(False, True)]


# ---- observation -----------------------------------------------------------------------------------


def test_observation_layout_and_range(large):
    heights = flat_heights(large, 5).at[3, 4].set(13)
    state = state_at(large, heights, [0, 7, 14])
    state = state.replace(belief=state.belief.at[2, 2].set(5.0))
    obs = np.asarray(observe(state, large))
    assert obs.shape == (34, 34, 5) and obs.dtype == np.float32
    assert obs.min() >= -1.0 and obs.max() <= 1.0
    assert obs[4, 5, 0] == pytest.approx(2 * 13 / 23 - 1) and obs[2, 2, 0] == pytest.approx(2 * 5 / 23 - 1)
    assert obs[3, 3, 1] == pytest.approx(float(2 * jax.nn.sigmoid(5.0) - 1), rel=1e-5) and obs[2, 2, 1] == 0.0
    assert obs[2, 2, 2] == pytest.approx(1.0) and obs[3, 3, 2] < 1.0
    assert obs[1, 8, 3] == pytest.approx(2 * 14 / 23 - 1) and (obs[..., 3] == -1).sum() == 34 * 34 - 1
    np.testing.assert_array_equal(obs[0:3, 7:10, 4], np.eye(3))  # P_R centred at padded (1, 8)
    assert np.count_nonzero(obs[..., 4]) == 3
    np.testing.assert_array_equal(obs[0, :, :3], 0.0)  # padding ring


# ---- functional properties -------------------------------------------------------------------------


def test_step_compiles_once(large):
    counted = chex.assert_max_traces(env.step, n=1)
    stepper = jax.jit(counted, static_argnums=3)
    _, state = reset(jax.random.key(0), large, random_bank(large))
    for i in range(4):
        _, state, *_ = stepper(jax.random.key(i), state, i % 8, large)
    chex.clear_trace_counter()


def test_jit_equals_no_jit_and_same_key_same_trajectory(large):
    bank = random_bank(large)
    _, state = reset(jax.random.key(4), large, bank)
    with jax.disable_jit():
        eager = env.step(jax.random.key(5), state, 3, large)
    jitted = step(jax.random.key(5), state, 3, large)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    first = rollout(jax.random.key(6), state, large, 20)
    second = rollout(jax.random.key(6), state, large, 20)
    for (s1, r1, _), (s2, r2, _) in zip(first, second):
        assert float(r1) == float(r2)
        for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s2)):
            np.testing.assert_array_equal(a, b)


def test_vmap_over_envs_equals_a_python_loop(large):
    bank = random_bank(large, n=6)
    keys = jax.random.split(jax.random.key(7), 5)
    obs, states = jax.jit(jax.vmap(env.reset, in_axes=(0, None, None)), static_argnums=1)(keys, large, bank)
    assert len(set(np.asarray(states.map_id).tolist() + [-9])) > 2  # different maps per env
    actions = jnp.arange(5) % 8
    step_keys = jax.random.split(jax.random.key(8), 5)
    batched = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)), static_argnums=3)(step_keys, states, actions, large)
    for i in range(5):
        state_i = jax.tree.map(lambda x: x[i], states)
        single = step(step_keys[i], state_i, actions[i], large)
        for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-6, atol=1e-6)


def test_scan_rollout_with_auto_reset(large):
    params = dataclasses.replace(large, max_steps=7)
    bank = random_bank(params)
    _, state = reset(jax.random.key(0), params, bank)

    def body(state, key):
        key_action, key_step = jax.random.split(key)
        action = jax.random.randint(key_action, (), 0, params.n_actions)
        obs, state, reward, terminated, truncated, info = env.step_auto_reset(key_step, state, action, params, bank)
        return state, (state.step, truncated, info["final_state"].step)

    _, (steps, truncated, final_steps) = jax.jit(lambda s, k: jax.lax.scan(body, s, k))(
        state, jax.random.split(jax.random.key(1), 20)
    )
    assert np.asarray(steps).tolist() == [1, 2, 3, 4, 5, 6, 0] * 2 + [1, 2, 3, 4, 5, 6]
    assert np.flatnonzero(np.asarray(truncated)).tolist() == [6, 13]
    assert np.asarray(final_steps)[6] == 7


@pytest.mark.parametrize(
    "params",
    [
        EnvParams.large(),
        EnvParams.small(),
        EnvParams.large(collision_mode="terminate"),
        EnvParams.large(action_set="full", altitude=17),
    ],
    ids=["large", "small", "terminate", "full-3d"],
)
def test_jax_step_equals_numpy_reference(params):
    bank = random_bank(params, seed=11)
    _, state = reset(jax.random.key(0), params, bank)
    key = jax.random.key(1)
    for i in range(60):
        key, k_action, k_noise = jax.random.split(key, 3)
        action = int(jax.random.randint(k_action, (), 0, params.n_actions))
        noise = env.draw_noise(k_noise, params)
        expected, reward, terminated, truncated, _ = reference_step(
            jax.tree.map(np.asarray, state), action, jax.tree.map(np.asarray, noise), params
        )
        _, state, got_reward, got_terminated, got_truncated, _ = step_with_noise(state, action, noise, params)
        for field in dataclasses.fields(state):
            got, want = np.asarray(getattr(state, field.name)), np.asarray(getattr(expected, field.name))
            if got.dtype.kind == "f":
                np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3, err_msg=field.name)
            else:
                np.testing.assert_array_equal(got, want, err_msg=field.name)
        assert float(got_reward) == pytest.approx(reward, abs=1e-5)
        assert (bool(got_terminated), bool(got_truncated)) == (terminated, truncated)
        if terminated:
            _, state = reset(jax.random.key(100 + i), params, bank)


def test_first_occurrence_marks_one_ray_per_cell():
    cells = jnp.array([5, 3, 5, 7, 3, 9], jnp.int32)
    valid = jnp.array([False, True, True, True, True, True])
    np.testing.assert_array_equal(env.first_occurrence(cells, valid, 10), [0, 1, 1, 1, 0, 1])


# ---- maps handed to reset ------------------------------------------------------------------------


@pytest.mark.parametrize("low, high", [(15, 22), (-3, 10)])
def test_reset_rejects_maps_out_of_the_height_range(large, key, low, high):
    from mapping_jax.maps import MapBank, TerrainGenerator

    heights = np.random.default_rng(0).integers(low, high + 1, (2, 32, 32))
    heights[0, 0, :2] = low, high
    bad = MapBank(jnp.asarray(heights, jnp.int32))
    message = rf"map heights span {low}\.\.{high} but must lie in 0\.\.13"
    with pytest.raises(ValueError, match=message):
        env.reset(key, large, bad)
    with pytest.raises(ValueError, match=message):  # maps closed over by a jitted function: checked at trace time
        jax.jit(lambda k: env.reset(k, large, bad))(key)
    with pytest.raises(ValueError, match=message):
        jax.vmap(env.reset, in_axes=(0, None, None))(jax.random.split(key, 2), large, bad)
    with pytest.raises(ValueError, match="generated heights span"):
        env.reset(key, large, TerrainGenerator(shape=(32, 32), levels=(5, 20)))
