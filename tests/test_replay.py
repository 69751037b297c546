"""Tests for agents.replay: storage, sum-tree PER, rank-based PER, n-step returns."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import replay as rp


def _items(values) -> dict:
    """A small item pytree: an int8 'image' and a float id, batch of len(values)."""
    values = jnp.asarray(values, jnp.float32)
    return {"image": jnp.broadcast_to(values[:, None, None], (values.shape[0], 2, 3)).astype(jnp.int8), "id": values}


EXAMPLE = {"image": jnp.zeros((2, 3), jnp.int8), "id": jnp.zeros((), jnp.float32)}


def _per_with_priorities(leaf_values: np.ndarray) -> rp.PrioritizedReplay:
    """A PER holding len(leaf_values) items whose leaves p^alpha are `leaf_values` (alpha=1, eps=0)."""
    n = len(leaf_values)
    replay = rp.per_add(rp.per_init(EXAMPLE, n), _items(np.arange(n)))
    return rp.per_update(replay, jnp.arange(n), jnp.asarray(leaf_values, jnp.float32), alpha=1.0, eps=0.0)


# ---------------------------------------------------------------------------
# Storage and helpers
# ---------------------------------------------------------------------------


def test_storage_wraps_around_and_gets_items():
    storage = rp.storage_init(EXAMPLE, 5)
    storage, idx = rp.storage_add(storage, _items([0, 1, 2]))
    np.testing.assert_array_equal(idx, [0, 1, 2])
    storage, idx = rp.storage_add(storage, _items([3, 4, 5, 6]))
    np.testing.assert_array_equal(idx, [3, 4, 0, 1])
    assert int(storage.size) == 5 and int(storage.next_index) == 2
    got = rp.storage_get(storage, jnp.array([0, 1, 2, 4]))
    np.testing.assert_array_equal(got["id"], [5, 6, 2, 4])
    np.testing.assert_array_equal(got["image"][:, 1, 2], [5, 6, 2, 4])
    assert got["image"].dtype == jnp.int8


def test_bytes_per_item_and_schedule():
    item = {
        "belief": jax.ShapeDtypeStruct((32, 32), jnp.int8),
        "pose": jax.ShapeDtypeStruct((4,), jnp.int16),
        "reward": jax.ShapeDtypeStruct((), jnp.float32),
    }
    assert rp.bytes_per_item(item) == 1024 + 8 + 4
    assert rp.bytes_per_item(EXAMPLE) == 6 + 4
    np.testing.assert_allclose([rp.linear_schedule(s, 0.4, 1.0, 100) for s in (0, 50, 100, 1000)], [0.4, 0.7, 1.0, 1.0])


# ---------------------------------------------------------------------------
# Sum-tree PER
# ---------------------------------------------------------------------------


def test_per_sampling_frequencies_match_priorities():
    rng = np.random.default_rng(0)
    leaves = rng.uniform(0.1, 3.0, size=37).astype(np.float32)  # 37: tree padded to 64 leaves
    leaves[5] = 0.0  # a zero-priority slot must never be sampled
    replay = _per_with_priorities(leaves)
    keys = jax.random.split(jax.random.PRNGKey(0), 1000)
    indices = jax.jit(jax.vmap(lambda k: rp.per_sample(replay, k, 100, 1.0).indices))(keys)
    indices = np.asarray(indices).ravel()  # 100k samples
    counts = np.bincount(indices, minlength=64)
    assert counts[37:].sum() == 0 and counts[5] == 0
    expected = leaves / leaves.sum() * indices.size
    mask = expected > 0
    chi2 = np.sum((counts[:37][mask] - expected[mask]) ** 2 / expected[mask])
    # 35 degrees of freedom; stratification makes it even tighter. P(chi2 > 70) ~ 4e-4.
    assert chi2 < 70.0, chi2


def test_per_importance_weights_match_eq22_by_hand():
    replay = _per_with_priorities(np.array([1.0, 2.0, 3.0, 4.0], np.float32))
    sample = rp.per_sample(replay, jax.random.PRNGKey(3), 4, beta=0.5)
    # Stratified with B = N: one index per quarter of the mass [0,10): 0-2.5, 2.5-5, 5-7.5, 7.5-10.
    # Cumulative mass: slot0 [0,1), slot1 [1,3), slot2 [3,6), slot3 [6,10).
    idx = np.asarray(sample.indices)
    assert idx[0] in (0, 1) and idx[1] in (1, 2) and idx[2] in (2, 3) and idx[3] == 3
    probabilities = np.array([0.1, 0.2, 0.3, 0.4])[idx]
    np.testing.assert_allclose(sample.probabilities, probabilities, rtol=1e-6)
    weights = (1.0 / (4 * probabilities)) ** 0.5
    np.testing.assert_allclose(sample.weights, weights / weights.max(), rtol=1e-6)
    np.testing.assert_array_equal(sample.items["id"], idx.astype(np.float32))


def test_per_update_uses_alpha_eps_and_insert_uses_max_priority():
    replay = rp.per_add(rp.per_init(EXAMPLE, 6), _items([0, 1, 2, 3]))
    np.testing.assert_allclose(replay.tree[8:14], [1, 1, 1, 1, 0, 0])  # initial max priority 1
    replay = rp.per_update(replay, jnp.array([1, 2]), jnp.array([-3.0, 0.0]), alpha=0.5, eps=0.01)
    np.testing.assert_allclose(replay.tree[9:11], [3.01**0.5, 0.01**0.5], rtol=1e-6)
    replay = rp.per_add(replay, _items([4]))
    np.testing.assert_allclose(replay.tree[12], 3.01**0.5, rtol=1e-6)  # new item: max priority
    np.testing.assert_allclose(replay.tree[1], 1 + 1 + 2 * 3.01**0.5 + 0.1, rtol=1e-6)  # slots 0, 3, 1, 4, 2


def test_sum_tree_has_no_drift_and_handles_duplicates():
    capacity = 1000
    tree = rp.per_init(EXAMPLE, capacity).tree
    update = jax.jit(rp.sum_tree_set)
    rng = np.random.default_rng(1)
    leaves = np.zeros(capacity, np.float64)
    for _ in range(500):
        slots = rng.integers(0, capacity, size=64)
        slots[:8] = slots[8:16]  # force duplicates
        values = rng.uniform(0, 100, size=64).astype(np.float32) * rng.choice([1e-3, 1.0, 1e3], size=64)
        tree = update(tree, jnp.asarray(slots), jnp.asarray(values))
        for s, v in zip(slots, values):  # sequential reference: the last write wins
            leaves[s] = v
    tree = np.asarray(tree)
    np.testing.assert_array_equal(tree[1024 : 1024 + capacity], leaves.astype(np.float32))
    # Every internal node equals the float32 sum of its children ...
    np.testing.assert_array_equal(tree[1:1024], tree[2:2048:2] + tree[3:2048:2])
    # ... so the root matches the float64 sum of the leaves to float32 precision.
    np.testing.assert_allclose(tree[1], leaves.sum(), rtol=1e-5)


def test_per_jit_equals_no_jit():
    rng = np.random.default_rng(2)
    replay = _per_with_priorities(rng.uniform(0.1, 2.0, 20).astype(np.float32))
    key = jax.random.PRNGKey(4)
    for fn_jit, fn in [(jax.jit(rp.per_sample, static_argnames="batch_size"), rp.per_sample)]:
        a, b = fn_jit(replay, key, 8, 0.4), fn(replay, key, 8, 0.4)
        jax.tree.map(np.testing.assert_allclose, a, b)
    indices = jnp.array([3, 3, 7, 19, 0, 3])
    priorities = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    a = jax.jit(rp.per_update)(replay, indices, priorities)
    b = rp.per_update(replay, indices, priorities)
    np.testing.assert_array_equal(a.tree, b.tree)
    np.testing.assert_allclose(a.tree[32 + 3], (6.0 + 1e-6) ** 0.6, rtol=1e-6)  # last duplicate wins


# ---------------------------------------------------------------------------
# Rank-based PER
# ---------------------------------------------------------------------------


def _ranked_replay(abs_td: np.ndarray, alpha: float) -> rp.RankReplay:
    n = len(abs_td)
    replay = rp.rank_add(rp.rank_init(EXAMPLE, n, alpha=alpha), _items(np.arange(n)))
    replay = rp.rank_update(replay, jnp.arange(n), jnp.asarray(abs_td, jnp.float32))
    return rp.rank_rerank(replay)


def test_rank_sampling_follows_inverse_rank_power():
    alpha, n = 0.7, 30
    abs_td = np.random.default_rng(0).permutation(n).astype(np.float32) + 0.5
    replay = _ranked_replay(abs_td, alpha)
    rank_of_slot = np.argsort(np.argsort(-abs_td))  # 0 = largest |delta|
    np.testing.assert_array_equal(np.asarray(replay.slot_by_rank)[rank_of_slot], np.arange(n))

    keys = jax.random.split(jax.random.PRNGKey(1), 1000)
    indices = jax.jit(jax.vmap(lambda k: rp.rank_sample(replay, k, 100, 1.0).indices))(keys)
    indices = np.asarray(indices).ravel()  # 100k samples
    counts_by_rank = np.bincount(rank_of_slot[indices], minlength=n)
    p = np.arange(1, n + 1) ** -alpha
    p /= p.sum()
    expected = p * indices.size
    chi2 = np.sum((counts_by_rank - expected) ** 2 / expected)
    assert chi2 < 65.0, chi2  # 29 degrees of freedom
    # probabilities / IS weights from the rank probabilities (eq. 22)
    s = rp.rank_sample(replay, keys[0], 100, 1.0)
    np.testing.assert_allclose(s.probabilities, p[rank_of_slot[np.asarray(s.indices)]], rtol=1e-5)
    w = (1.0 / (n * np.asarray(s.probabilities))) ** 1.0
    np.testing.assert_allclose(s.weights, w / w.max(), rtol=1e-5)


def test_rank_new_items_on_top_and_rerank_every_m():
    replay = rp.rank_init(EXAMPLE, 8, alpha=1.0)
    replay = rp.rank_add(replay, _items([0, 1, 2, 3]))
    replay = rp.rank_update(replay, jnp.arange(4), jnp.array([1.0, 5.0, 3.0, 0.5]))
    replay = rp.rank_rerank(replay)
    np.testing.assert_array_equal(replay.slot_by_rank[:4], [1, 2, 0, 3])
    assert set(np.asarray(replay.slot_by_rank[4:])) == {4, 5, 6, 7}  # empty slots last

    replay = rp.rank_add(replay, _items([10, 11]))  # into slots 4, 5 -> ranks 1, 2 (newest first)
    assert int(replay.num_new) == 2
    # B = size = 6 strata of the 1/r CDF: the first stratum is always rank 1, i.e. the newest item.
    s = rp.rank_sample(replay, jax.random.PRNGKey(0), 6, 1.0)
    assert int(s.indices[0]) == 5
    np.testing.assert_allclose(s.probabilities[0], 1.0 / np.sum(1.0 / np.arange(1, 7)), rtol=1e-6)
    assert set(np.asarray(s.indices)) <= {0, 1, 2, 3, 4, 5}

    # Updates only take effect at a re-rank, which rank_maybe_rerank does every M = 3 steps.
    replay = rp.rank_update(replay, jnp.array([3, 4, 5]), jnp.array([9.0, 0.1, 4.0]))
    maybe = jax.jit(functools.partial(rp.rank_maybe_rerank, every=3))
    not_yet = maybe(replay, jnp.int32(1))
    np.testing.assert_array_equal(not_yet.slot_by_rank, replay.slot_by_rank)
    assert int(not_yet.num_new) == 2
    reranked = maybe(replay, jnp.int32(3))
    np.testing.assert_array_equal(reranked.slot_by_rank[:6], [3, 1, 5, 2, 0, 4])
    assert int(reranked.num_new) == 0

    # jit == no-jit for sample and update
    key = jax.random.PRNGKey(9)
    a = jax.jit(rp.rank_sample, static_argnames="batch_size")(reranked, key, 4, 0.5)
    jax.tree.map(np.testing.assert_allclose, a, rp.rank_sample(reranked, key, 4, 0.5))
    idx, td = jnp.array([0, 0, 2]), jnp.array([1.0, -7.0, 2.0])
    np.testing.assert_array_equal(jax.jit(rp.rank_update)(reranked, idx, td).abs_td, rp.rank_update(reranked, idx, td).abs_td)
    assert float(rp.rank_update(reranked, idx, td).abs_td[0]) == 7.0  # last duplicate wins, |.|


# ---------------------------------------------------------------------------
# n-step returns
# ---------------------------------------------------------------------------


def test_n_step_return_with_termination_and_truncation_inside_window():
    gamma = 0.9
    # Columns are 4 envs, rows the 3 window steps.
    rewards = jnp.array([[1.0, 1.0, 1.0, 1.0], [2.0, 2.0, 2.0, 2.0], [4.0, 4.0, 4.0, 4.0]])
    terminated = jnp.array([[0, 0, 0, 1], [0, 1, 0, 0], [0, 0, 0, 0]], bool)
    truncated = jnp.array([[0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], bool)
    returns, discount, last = rp.n_step_return(rewards, terminated, truncated, gamma)
    np.testing.assert_allclose(
        returns,
        [1 + 0.9 * 2 + 0.81 * 4, 1 + 0.9 * 2, 1 + 0.9 * 2, 1.0],  # full / terminal / truncated / terminal at 0
        rtol=1e-6,
    )
    np.testing.assert_allclose(discount, [0.9**3, 0.0, 0.9**2, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(last, [2, 1, 1, 0])


def test_nstep_ring_emits_each_step_once_without_crossing_episodes():
    gamma, n = 0.5, 3
    # One env: episode A = steps 0..3, truncated after step 3; episode B = steps 4..5, terminated after 5.
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    truncated = [0, 0, 0, 1, 0, 0, 0, 0]
    terminated = [0, 0, 0, 0, 0, 1, 0, 0]
    ring = rp.nstep_init({"t": jnp.zeros((1,), jnp.int32)}, n)
    push = jax.jit(rp.nstep_push)
    emit = jax.jit(functools.partial(rp.nstep_emit, discount=gamma))
    emitted = []
    for t in range(8):
        ring = push(ring, {"t": jnp.array([t])}, jnp.array([rewards[t]]), jnp.array([terminated[t]], bool), jnp.array([truncated[t]], bool))
        out = emit(ring)
        assert bool(out.valid) == (t >= n - 1)
        if out.valid:
            emitted.append((int(out.first["t"][0]), int(out.last["t"][0]), float(out.n_step_return[0]), float(out.bootstrap_discount[0])))
    expected = [
        (0, 2, 1 + 0.5 * 2 + 0.25 * 3, 0.125),
        (1, 3, 2 + 0.5 * 3 + 0.25 * 4, 0.125),  # ends at the truncation: bootstrap from step 3's next state
        (2, 3, 3 + 0.5 * 4, 0.25),
        (3, 3, 4.0, 0.5),
        (4, 5, 5 + 0.5 * 6, 0.0),  # terminated after step 5
        (5, 5, 6.0, 0.0),
    ]
    np.testing.assert_allclose(np.array(emitted), np.array(expected), rtol=1e-6)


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


def test_sample_update_insert_step_updates_the_tree_in_place():
    """A jitted scan of (sample, update, insert) must not copy the sum tree every step.

    Reads of the tree that XLA fuses into code after the priority update force
    a full copy per step (a 100x slowdown at 1.5M slots); see sum_tree_sample.
    """
    replay = rp.per_add(rp.per_init(EXAMPLE, 1000), _items(np.arange(1000)))
    batch = _items(np.arange(4))

    def step(replay, key):
        sample = rp.per_sample(replay, key, 32, 0.5)
        replay = rp.per_update(replay, sample.indices, sample.items["id"])
        return rp.per_add(replay, batch), sample.weights

    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    hlo = jax.jit(lambda r, k: jax.lax.scan(step, r, k), donate_argnums=0).lower(replay, keys).compile().as_text()
    tree_copies = [line for line in hlo.splitlines() if "f32[2048]" in line and " copy(" in line]
    assert not tree_copies, tree_copies


def test_sum_tree_build_equals_setting_every_leaf():
    leaves = jnp.asarray(np.random.default_rng(0).uniform(size=11), jnp.float32)
    built = rp.sum_tree_build(leaves, 16)
    expected = rp.sum_tree_set(jnp.zeros((32,), jnp.float32), jnp.arange(11), leaves)
    np.testing.assert_array_equal(np.asarray(built), np.asarray(expected))


def test_rank_leaf_values_by_hand():
    abs_td = jnp.asarray([0.5, -jnp.inf, jnp.inf, 2.0, 0.5], jnp.float32)
    got = np.asarray(rp.rank_leaf_values(abs_td, 0.5))
    # ranks: slot 2 (inf) 1, slot 3 2, slot 0 3, slot 4 4 (tie: lower slot first), slot 1 not sampleable.
    np.testing.assert_allclose(got, [3**-0.5, 0.0, 1.0, 2**-0.5, 4**-0.5], rtol=1e-6)


def test_set_last_wins():
    got = rp.set_last_wins(jnp.zeros((4,)), jnp.asarray([1, 3, 1]), jnp.asarray([5.0, 6.0, 7.0]))
    np.testing.assert_array_equal(np.asarray(got), [0.0, 7.0, 0.0, 6.0])
