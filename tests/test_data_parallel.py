"""The data-parallel learner (`schedule.devices` = 2) against the one-device learner, on two CPU devices.

conftest asks JAX for two CPU devices (`jax_num_cpu_devices`), so these run
in the default suite. Acting is the one-device learner's, env for env; a
gradient step on a batch split over the devices is the one-device step on
the whole batch (to float tolerance); a run is bitwise reproducible and
resumes exactly.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from agents.checkpoint import load_checkpoint, save_checkpoint
from agents.envs import coverage_env
from agents.learner import make_train
from agents.replay import sum_tree_build
from tests.test_learner import OPTIMISED, SMALL, assert_trees_equal, small_config

pytestmark = pytest.mark.skipif(jax.device_count() < 2, reason="needs 2 XLA devices (conftest asks for them)")


@pytest.fixture(scope="module")
def one_and_two():
    """(config, one-device fns, two-device fns) of the small gridworld learner."""
    config = small_config()
    two = small_config("schedule.devices=2")
    build = lambda config: make_train(config, coverage_env(config.env, SMALL), compiler_options=OPTIMISED)
    return config, build(config), build(two)


def columns(replay_leaf):
    """A two-device replay leaf (2, R, B/2, ...) as the one-device layout (R, B, ...)."""
    x = np.asarray(replay_leaf)
    return np.concatenate([x[0], x[1]], axis=1)


def test_two_devices_act_and_store_like_one(one_and_two):
    _, one, two = one_and_two
    a, b = one.init(jax.random.PRNGKey(1)), two.init(jax.random.PRNGKey(1))
    assert len(b.env_state.visits.sharding.device_set) == 2 and b.replay.rows.action.shape[0] == 2
    for _ in range(5):  # acting only: no updates, the same network
        a, metrics_a = one.act_block(a)
        b, metrics_b = two.act_block(b)
    assert two.act_block._cache_size() == 1  # compiled once: the state comes back sharded as it went in
    assert_trees_equal(a.env_state, b.env_state)
    assert_trees_equal(a.episode_return, b.episode_return)
    for x, y in zip(jax.tree.leaves(a.replay.rows), jax.tree.leaves(b.replay.rows), strict=True):
        np.testing.assert_array_equal(np.asarray(x), columns(y))
    for name in metrics_a:
        np.testing.assert_allclose(np.asarray(metrics_a[name]), np.asarray(metrics_b[name]), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(a.key), np.asarray(b.key))


def test_a_gradient_step_on_a_split_batch_is_the_step_on_the_whole_batch(one_and_two):
    config, one, two = one_and_two
    ts = one.init(jax.random.PRNGKey(2))
    for _ in range(10):
        ts, _ = one.act_block(ts)
    leaves = ts.replay.tree.shape[0] // 2  # priorities that differ: random leaves where the slot is sampleable
    priority = ts.replay.tree[leaves:] * jax.random.uniform(jax.random.PRNGKey(6), (leaves,), minval=0.1)
    ts = ts.replace(replay=ts.replay.replace(tree=sum_tree_build(priority, leaves)))
    batch = one.sample(jax.random.PRNGKey(3), ts.replay, 0.5)  # 16 items; each device gets 8
    assert float(batch.weight.min()) < 1.0  # PER weights that differ between the halves
    learner = (ts.variables, ts.target_variables, ts.opt_state, ts.updates)
    key = jax.random.PRNGKey(4)
    (params_one, _, adam_one, updates_one), (signal_one, stats_one) = one.gradient_step(*learner, batch, key)
    (params_two, _, adam_two, updates_two), (signal_two, stats_two) = two.gradient_step(*learner, batch, key)
    assert int(updates_one) == int(updates_two) == int(ts.updates) + 1
    for x, y in zip(jax.tree.leaves((params_one, adam_one)), jax.tree.leaves((params_two, adam_two)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-5, atol=1e-7)
    moved = [float(np.abs(np.asarray(x) - np.asarray(y)).max())
             for x, y in zip(jax.tree.leaves(params_one), jax.tree.leaves(ts.variables))]
    assert max(moved) > 1e-4  # the step changed the parameters
    np.testing.assert_allclose(np.asarray(signal_one), np.asarray(signal_two), rtol=1e-5)
    for name in ("loss", "q"):
        np.testing.assert_allclose(float(stats_one[name]), float(stats_two[name]), rtol=1e-5)


def test_two_device_training_is_reproducible_and_resumes_exactly(one_and_two, tmp_path):
    _, _, two = one_and_two
    straight = two.init(jax.random.PRNGKey(5))
    for _ in range(3):
        straight, metrics = two.chunk(straight)
    assert int(straight.updates) > 0 and np.isfinite(np.asarray(metrics["loss"])).all()
    params = jax.tree.leaves(straight.variables)[0]
    assert params.sharding.is_fully_replicated  # replicated, not split, after the updates
    straight = jax.device_get(straight)

    interrupted, _ = two.chunk(two.init(jax.random.PRNGKey(5)))
    path = save_checkpoint(tmp_path, interrupted, {"iteration": 20}, tag=20)
    del interrupted
    restored, _ = load_checkpoint(path, jax.eval_shape(two.init, jax.random.PRNGKey(0)))
    resumed = two.put(restored)
    for _ in range(2):
        resumed, _ = two.chunk(resumed)
    assert_trees_equal(straight, resumed)
    assert two.train_block._cache_size() == 1  # the restored state too is sharded as init leaves it


def test_devices_must_divide_the_envs_and_the_batch():
    with pytest.raises(ValueError, match=r"num_envs=4 must be a multiple of devices=3"):
        small_config("schedule.devices=3")
    with pytest.raises(ValueError, match=r"batch_size=18 must be a multiple of devices=4"):
        small_config("schedule.devices=4", "batch_size=18")
    config = small_config("schedule.devices=4")  # valid, but more devices than JAX has
    with pytest.raises(ValueError, match="schedule.devices=4 but JAX sees 2 device"):
        make_train(config, coverage_env(config.env, SMALL))
