"""agents.replay: the sum tree, rank priorities, IS weights, and the learner's rows, n-step targets and PER updates.

The learner's replay is tested here on a scripted "counter" env whose state is
just the step number t, so every stored state, return and bootstrap state can
be checked by hand; `tests/test_learner.py` tests it inside training.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import replay as rp
from agents.config import ReplayConfig, ScheduleConfig, TrainConfig
from agents.envs import LearnerEnv


def counter_env() -> LearnerEnv:
    """State {"t": step number}; observation [t]; the replay stores t as int16."""
    state = lambda t: {"t": jnp.asarray(t, jnp.int32)}
    return LearnerEnv(
        obs_shape=(1,), num_actions=3, collision_penalty=-1.0, initial_entropy=1.0, max_steps=100, episode_metrics=(),
        reset=lambda key: (jnp.zeros((1,)), state(0)),
        step=lambda key, s, a: (jnp.zeros((1,)), state(s["t"] + 1), jnp.float32(0), False, False, {}),
        observe=lambda s: s["t"][None].astype(jnp.float32),
        legal_mask=lambda s: jnp.ones((3,), bool),
        entropy=lambda s: jnp.float32(1.0),
        compact=lambda s: {"t": s["t"].astype(jnp.int16)},
        expand=lambda c: c["t"][None].astype(jnp.float32),
    )


def config(rows: int = 12, num_envs: int = 2, **replay) -> TrainConfig:
    replay = {"n_step": 3, "gamma": 0.5, "batch_size": 4, **replay}
    return TrainConfig(replay=ReplayConfig(buffer_size=rows * num_envs, **replay),
                       schedule=ScheduleConfig(num_envs=num_envs, learning_starts=4, env_steps_per_update=num_envs))


def fill(fns, rewards, terminated, truncated, collision=None):
    """Store T scripted rows of B envs (arrays (T, B)); the state of row t is t; illegal action 2."""
    replay = fns.init()
    rewards = np.asarray(rewards, np.float32)
    collision = np.zeros_like(rewards, bool) if collision is None else np.asarray(collision)
    store = jax.jit(fns.store)
    for t in range(rewards.shape[0]):
        info = {"collision": jnp.asarray(collision[t]), "action_taken": jnp.ones(rewards.shape[1], jnp.int32),
                "action_requested": jnp.where(jnp.asarray(collision[t]), 2, 1)}
        replay = store(replay, {"t": jnp.full(rewards.shape[1], t, jnp.int32)}, jnp.asarray(rewards[t]),
                       jnp.asarray(terminated[t], bool), jnp.asarray(truncated[t], bool), info)
    return replay


def only(replay, slot: int):
    """The replay with a single sampleable slot."""
    return replay.replace(tree=rp.sum_tree_set(jnp.zeros_like(replay.tree), jnp.array([slot]), jnp.ones((1,))))


# ---------------------------------------------------------------------------
# Rows, n-step targets, Figure 9
# ---------------------------------------------------------------------------


def test_n_step_targets_stop_at_terminals_and_timeouts():
    """Env 0 runs through; env 1 terminates after step 3, and its next episode is truncated after step 6."""
    fns = rp.make_replay(config(), counter_env())
    T = 10
    rewards = np.tile(2.0 ** np.arange(T)[:, None], (1, 2))  # reward of row t: 2^t
    terminated = np.zeros((T, 2), bool)
    truncated = np.zeros((T, 2), bool)
    terminated[3, 1] = True
    truncated[6, 1] = True
    replay = fill(fns, rewards, terminated, truncated)
    sample = jax.jit(fns.sample)
    gamma = 0.5

    def target(row, env):
        batch = sample(jax.random.key(0), only(replay, (row * 2 + env) * 2), jnp.float32(1.0))
        return float(batch.ret[0]), float(batch.discount[0]), float(batch.next_obs[0, 0]), float(batch.obs[0, 0])

    # Full 3-step return along the taken actions, bootstrap gamma^3 at s_{t+3}.
    assert target(1, 0) == (2 + gamma * 4 + gamma**2 * 8, gamma**3, 4.0, 1.0)
    # A terminal inside the window: the return stops there, discount 0.
    ret, discount, _, _ = target(2, 1)
    assert (ret, discount) == (4 + gamma * 8, 0.0)
    # A timeout inside the window is not terminal: bootstrap at the last stored state of the episode.
    assert target(5, 1) == (32.0, gamma, 6.0, 5.0)
    # The timed-out row's own transition (its final state is not stored) is never sampleable.
    assert float(replay.priority[6, 1, 0]) == 0.0 and float(replay.priority[5, 1, 0]) > 0
    # The newest row waits for its successor.
    assert np.all(np.asarray(replay.priority[T - 1, :, 0]) == 0.0)
    # Near the newest row the return is cut to the stored rows.
    assert target(T - 2, 0) == (2.0 ** (T - 2), gamma, T - 1.0, T - 2.0)


def test_illegal_transitions_are_terminal_and_share_the_stored_state():
    """Figure 9: (s, a_illegal, r = -1, terminal) beside (s, a_taken, r, s'), both sampleable."""
    fns = rp.make_replay(config(), counter_env())
    collision = np.zeros((6, 2), bool)
    collision[2, 0] = True
    replay = fill(fns, np.ones((6, 2)), np.zeros((6, 2)), np.zeros((6, 2)), collision)
    assert float(replay.priority[2, 0, 1]) == float(replay.max_priority) > 0
    assert float(replay.priority[2, 1, 1]) == 0.0  # no collision there
    key = jax.random.key(1)
    sample = jax.jit(fns.sample)
    illegal = sample(key, only(replay, (2 * 2 + 0) * 2 + 1), jnp.float32(1.0))
    legal = sample(key, only(replay, (2 * 2 + 0) * 2), jnp.float32(1.0))
    np.testing.assert_array_equal(illegal.action, 2)
    np.testing.assert_array_equal(illegal.ret, -1.0)
    np.testing.assert_array_equal(illegal.discount, 0.0)
    np.testing.assert_array_equal(legal.action, 1)
    np.testing.assert_array_equal(illegal.obs, legal.obs)
    np.testing.assert_array_equal(legal.obs[:, 0], 2.0)


def test_ring_wraps_around():
    fns = rp.make_replay(config(rows=5, num_envs=1), counter_env())
    replay = fill(fns, np.ones((8, 1)), np.zeros((8, 1)), np.zeros((8, 1)))
    np.testing.assert_array_equal(np.asarray(replay.rows.state["t"][:, 0]), [5, 6, 7, 3, 4])
    assert int(replay.ptr) == 3 and int(replay.count) == 5
    # The legal slot of the newest row (7, at row 2) waits; the one of row 1 (6) is sampleable.
    assert float(replay.priority[2, 0, 0]) == 0.0 and float(replay.priority[1, 0, 0]) > 0


# ---------------------------------------------------------------------------
# Priority updates
# ---------------------------------------------------------------------------


def _batch(slots, weight=None):
    slots = jnp.asarray(slots, jnp.int32)
    weight = jnp.ones(slots.shape) if weight is None else jnp.asarray(weight)
    return rp.Batch(*(jnp.zeros(slots.shape),) * 5, weight, slots, slots, slots)


def test_proportional_update_uses_alpha_eps_and_max_priority():
    fns = rp.make_replay(config(alpha=0.5, eps=0.01), counter_env())
    replay = fill(fns, np.ones((4, 2)), np.zeros((4, 2)), np.zeros((4, 2)))
    replay = fns.update(replay, _batch([0, 2, 4, 0], weight=[1, 1, 0, 1]), jnp.array([3.0, 0.0, 9.0, 1.0]))
    leaves = np.asarray(replay.priority).reshape(-1)
    np.testing.assert_allclose(leaves[[0, 2]], [1.01**0.5, 0.01**0.5], rtol=1e-6)  # slot 0: the last duplicate wins
    assert leaves[4] == 0.0  # weight 0 (invalid): stays unsampleable
    # max_priority: the largest leaf value written so far (the overwritten duplicate counts too).
    np.testing.assert_allclose(float(replay.max_priority), 3.01**0.5, rtol=1e-6)
    replay = fns.update(replay, _batch([6]), jnp.array([8.99]))
    np.testing.assert_allclose(float(replay.max_priority), 3.0, rtol=1e-6)


def test_uniform_priorities_are_one_for_every_sampleable_item():
    fns = rp.make_replay(config(priority="uniform"), counter_env())
    replay = fill(fns, np.ones((4, 2)), np.zeros((4, 2)), np.zeros((4, 2)))
    leaves = np.asarray(replay.priority).reshape(-1)
    assert set(leaves.tolist()) == {0.0, 1.0} and (leaves == 1).sum() == 6  # 3 rows with a next state, 2 envs
    replay = fns.update(replay, _batch([0, 2, 1], weight=[1, 1, 0]), jnp.array([3.0, 0.0, 9.0]))  # 1: illegal slot
    np.testing.assert_array_equal(np.asarray(replay.priority).reshape(-1), leaves)  # the signal is ignored
    assert float(replay.max_priority) == 1.0


def test_rank_update_records_the_signal_and_rerank_ranks_it():
    fns = rp.make_replay(config(scheme="rank", alpha=1.0), counter_env())
    replay = fill(fns, np.ones((4, 2)), np.zeros((4, 2)), np.zeros((4, 2)))
    sampleable = np.asarray(replay.priority).reshape(-1) > 0
    np.testing.assert_array_equal(np.isinf(replay.signal[: sampleable.size]) & (replay.signal[: sampleable.size] > 0),
                                  sampleable)  # new items rank on top
    replay = fns.update(replay, _batch([0, 2, 4, 0]), jnp.array([3.0, 5.0, 4.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(replay.signal)[[0, 2, 4]], [1.0, 5.0, 4.0])
    tree_before = np.asarray(replay.tree)
    replay = fns.rerank(replay)
    assert not np.array_equal(tree_before, np.asarray(replay.tree))
    np.testing.assert_array_equal(np.asarray(replay.tree), np.asarray(rp.sum_tree_build(
        rp.rank_leaf_values(replay.signal, 1.0), replay.tree.shape[0] // 2)))


# ---------------------------------------------------------------------------
# Sum tree, rank priorities, IS weights
# ---------------------------------------------------------------------------


def _tree(leaves: np.ndarray) -> jax.Array:
    num_leaves = rp.num_leaves_for(len(leaves))
    return rp.sum_tree_build(jnp.asarray(leaves, jnp.float32), num_leaves)


def test_sum_tree_sampling_frequencies_match_priorities():
    rng = np.random.default_rng(0)
    leaves = rng.uniform(0.1, 3.0, size=37).astype(np.float32)  # 37: tree padded to 64 leaves
    leaves[5] = 0.0  # a zero-priority slot must never be sampled
    tree = _tree(leaves)
    keys = jax.random.split(jax.random.PRNGKey(0), 1000)
    slots, probs = jax.jit(jax.vmap(lambda k: rp.sum_tree_sample(tree, k, 100)))(keys)
    slots = np.asarray(slots).ravel()  # 100k samples
    counts = np.bincount(slots, minlength=64)
    assert counts[37:].sum() == 0 and counts[5] == 0
    np.testing.assert_allclose(np.asarray(probs).ravel(), leaves[slots] / leaves.sum(), rtol=1e-5)
    expected = leaves / leaves.sum() * slots.size
    mask = expected > 0
    chi2 = np.sum((counts[:37][mask] - expected[mask]) ** 2 / expected[mask])
    assert chi2 < 70.0, chi2  # 35 degrees of freedom; P(chi2 > 70) ~ 4e-4


def test_importance_weights_match_eq22_by_hand():
    p = jnp.array([0.1, 0.2, 0.3, 0.4])
    w = (1.0 / (4 * np.asarray(p))) ** 0.5
    np.testing.assert_allclose(rp.importance_weights(p, 4, 0.5), w / w.max(), rtol=1e-6)


def test_rank_sampling_follows_inverse_rank_power():
    alpha, n = 0.7, 30
    signal = np.random.default_rng(0).permutation(n).astype(np.float32) + 0.5
    tree = _tree(np.asarray(rp.rank_leaf_values(jnp.asarray(signal), alpha)))
    keys = jax.random.split(jax.random.PRNGKey(1), 1000)
    slots = np.asarray(jax.jit(jax.vmap(lambda k: rp.sum_tree_sample(tree, k, 100)[0]))(keys)).ravel()
    rank_of_slot = np.argsort(np.argsort(-signal))  # 0 = largest signal
    counts = np.bincount(rank_of_slot[slots], minlength=n)
    p = np.arange(1, n + 1) ** -alpha
    expected = p / p.sum() * slots.size
    assert np.sum((counts - expected) ** 2 / expected) < 65.0  # 29 degrees of freedom


def test_sum_tree_has_no_drift_and_handles_duplicates():
    capacity = 1000
    tree = jnp.zeros((2048,), jnp.float32)
    update = jax.jit(rp.sum_tree_set)
    rng = np.random.default_rng(1)
    leaves = np.zeros(capacity, np.float64)
    for _ in range(200):
        slots = rng.integers(0, capacity, size=64)
        slots[:8] = slots[8:16]  # force duplicates
        values = rng.uniform(0, 100, size=64).astype(np.float32) * rng.choice([1e-3, 1.0, 1e3], size=64)
        tree = update(tree, jnp.asarray(slots), jnp.asarray(values))
        for s, v in zip(slots, values):  # sequential reference: the last write wins
            leaves[s] = v
    tree = np.asarray(tree)
    np.testing.assert_array_equal(tree[1024: 1024 + capacity], leaves.astype(np.float32))
    np.testing.assert_array_equal(tree[1:1024], tree[2:2048:2] + tree[3:2048:2])  # parents = left + right
    np.testing.assert_allclose(tree[1], leaves.sum(), rtol=1e-5)


def test_sum_tree_sample_jit_equals_no_jit():
    tree = _tree(np.random.default_rng(2).uniform(0.1, 2.0, 20))
    key = jax.random.PRNGKey(4)
    a = jax.jit(rp.sum_tree_sample, static_argnums=2)(tree, key, 8)
    jax.tree.map(np.testing.assert_array_equal, a, rp.sum_tree_sample(tree, key, 8))


def test_duplicate_resolution_small_and_large_batches_agree():
    rng = np.random.default_rng(3)
    for batch in (40, 2000):  # (B, B) path and sort path
        indices = rng.integers(0, batch // 4, size=batch)
        values = rng.normal(size=batch).astype(np.float32)
        expected = {}
        for i, v in zip(indices, values):
            expected[i] = v  # the last occurrence wins
        got = np.asarray(rp._last_occurrence_values(jnp.asarray(indices), jnp.asarray(values)))
        np.testing.assert_array_equal(got, [expected[i] for i in indices])


def test_sample_update_store_updates_the_tree_in_place():
    """A jitted scan of (sample, update, store) must not copy the sum tree every step.

    Reads of the tree that XLA fuses into code after the priority update force
    a full copy per step (a 100x slowdown at 1.5M slots); see sum_tree_sample.
    """
    fns = rp.make_replay(config(rows=512, num_envs=2), counter_env())
    replay = fill(fns, np.ones((6, 2)), np.zeros((6, 2)), np.zeros((6, 2)))
    info = {"collision": jnp.zeros(2, bool), "action_taken": jnp.ones(2, jnp.int32), "action_requested": jnp.ones(2, jnp.int32)}

    def step(replay, key):
        batch = fns.sample(key, replay, jnp.float32(0.5))
        replay = fns.update(replay, batch, batch.ret)
        replay = fns.store(replay, {"t": jnp.zeros(2, jnp.int32)}, jnp.ones(2), jnp.zeros(2, bool), jnp.zeros(2, bool), info)
        return replay, batch.weight

    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    hlo = jax.jit(lambda r, k: jax.lax.scan(step, r, k), donate_argnums=0).lower(replay, keys).compile().as_text()
    size = replay.tree.shape[0]
    tree_copies = [line for line in hlo.splitlines() if f"f32[{size}]" in line and " copy(" in line]
    assert not tree_copies, tree_copies


def test_sum_tree_build_equals_setting_every_leaf():
    leaves = jnp.asarray(np.random.default_rng(0).uniform(size=11), jnp.float32)
    expected = rp.sum_tree_set(jnp.zeros((32,), jnp.float32), jnp.arange(11), leaves)
    np.testing.assert_array_equal(np.asarray(rp.sum_tree_build(leaves, 16)), np.asarray(expected))


def test_rank_leaf_values_by_hand():
    signal = jnp.asarray([0.5, -jnp.inf, jnp.inf, 2.0, 0.5], jnp.float32)
    got = np.asarray(rp.rank_leaf_values(signal, 0.5))
    # ranks: slot 2 (inf) 1, slot 3 2, slot 0 3, slot 4 4 (tie: lower slot first), slot 1 not sampleable.
    np.testing.assert_allclose(got, [3**-0.5, 0.0, 1.0, 2**-0.5, 4**-0.5], rtol=1e-6)


def test_set_last_wins():
    got = rp.set_last_wins(jnp.zeros((4,)), jnp.asarray([1, 3, 1]), jnp.asarray([5.0, 6.0, 7.0]))
    np.testing.assert_array_equal(np.asarray(got), [0.0, 7.0, 0.0, 6.0])


def test_bytes_per_transition_counts_the_compact_state():
    cfg = config(rows=512, num_envs=2)
    # int16 state 2 + action 1 + illegal 1 + reward 4 + 3 flags + sum tree (2 * 2048 leaves * 4 bytes / 1024 rows)
    assert rp.bytes_per_transition(cfg, counter_env()) == 2 + 1 + 1 + 4 + 3 + 16
    with pytest.raises(ValueError, match="buffer_size"):
        config(rows=2, num_envs=2)


def test_the_replay_size_needs_only_the_maps_shape():
    """experiments.train sizes the replay from `shape_only_maps` (no map generation): the same bytes as the
    training bank's env."""
    from agents.envs import make_env
    from agents.presets import get_config
    from agents.runs import shape_only_maps, training_maps

    cfg = get_config("tiny")
    real = rp.bytes_per_transition(cfg, make_env(cfg.env, training_maps(cfg)[0]))
    assert rp.bytes_per_transition(cfg, make_env(cfg.env, shape_only_maps(cfg))) == real > 100
