"""Trainer tests: exploration schedule, Figure-9 storage, timeouts, compile-once, resume exactness."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import load_checkpoint, save_checkpoint
from agents.config import get_config
from agents.replay import rank_leaf_values, sum_tree_set
from agents.train import epsilon, make_train, summarize_chunk, theta
from mapping_jax.maps.bank import MapBank
from mapping_jax.observation import observe


def random_bank(params, n: int = 4, seed: int = 0) -> MapBank:
    """Smooth-ish random maps in the env's height range (valleys and hills)."""
    lo, hi = params.height_range
    x, y, _ = params.grid_shape
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=(n, x, y))
    for _ in range(4):  # cheap smoothing
        noise = (noise + np.roll(noise, 1, 1) + np.roll(noise, -1, 1) + np.roll(noise, 1, 2) + np.roll(noise, -1, 2)) / 5
    noise = (noise - noise.min(axis=(1, 2), keepdims=True)) / np.ptp(noise, axis=(1, 2), keepdims=True)
    return MapBank(jnp.asarray(np.round(lo + noise * (hi - lo)).astype(np.int32)))


def tiny(**overrides):
    base = dict(iterations_per_chunk=20)
    return get_config("tiny", **{**base, **overrides})


@pytest.fixture(scope="module")
def bank():
    return random_bank(get_config("tiny").env_params())


# ---------------------------------------------------------------------------
# Exploration (eq. 30)
# ---------------------------------------------------------------------------


def test_entropy_exploration_schedule():
    config = get_config("tiny", theta_decay_steps=1000, theta_final=0.1, exploration_off_step=3000)
    h0 = 32 * 32 * math.log(2.0)
    assert config.theta_start() == pytest.approx(h0)
    # eps = 1 on a fresh map at t = 0, theta / H on a partly explored one.
    assert float(epsilon(config, jnp.int32(0), jnp.float32(h0))) == pytest.approx(1.0, rel=1e-6)
    assert float(epsilon(config, jnp.int32(0), jnp.float32(2 * h0))) == pytest.approx(0.5, rel=1e-6)
    assert float(epsilon(config, jnp.int32(0), jnp.float32(0.5 * h0))) == 1.0  # clipped
    # theta decays exponentially: x0.1 after 1000 steps, x0.01 after 2000.
    assert float(theta(config, jnp.int32(1000))) == pytest.approx(0.1 * h0, rel=1e-5)
    assert float(theta(config, jnp.int32(2000))) == pytest.approx(0.01 * h0, rel=1e-5)
    assert float(epsilon(config, jnp.int32(1000), jnp.float32(h0))) == pytest.approx(0.1, rel=1e-5)
    # Less entropy left -> more exploration at the same time.
    eps = epsilon(config, jnp.int32(1500), jnp.array([h0, 0.5 * h0, 0.1 * h0], jnp.float32))
    assert np.all(np.diff(np.asarray(eps)) > 0)
    # Off from exploration_off_step on.
    assert float(epsilon(config, jnp.int32(2999), jnp.float32(0.01 * h0))) > 0
    assert float(epsilon(config, jnp.int32(3000), jnp.float32(0.01 * h0))) == 0.0
    never = dataclasses.replace(config, exploration_off_step=0)
    assert float(epsilon(never, jnp.int32(5000), jnp.float32(1e-3))) > 0


# ---------------------------------------------------------------------------
# Replay contents
# ---------------------------------------------------------------------------


def _collect(fns, iterations: int, key: int = 0):
    ts = fns.init(jax.random.PRNGKey(key))
    for _ in range(iterations // fns_config(fns).iterations_per_update):
        ts, _ = fns.block(ts, False)
    return ts


_CONFIGS = {}


def fns_config(fns):
    return _CONFIGS[id(fns)]


def _make(config, bank):
    fns = make_train(config, bank)
    _CONFIGS[id(fns)] = config
    return fns


@pytest.fixture(scope="module")
def collision_free_fns(bank):
    """Random exploration (eps ~ 1 throughout), short episodes, 3-step returns."""
    config = tiny(collision_free=True, exploration_off_step=0, theta_final=1.0, n_step=3, max_steps=6,
                  buffer_size=400)
    return _make(config, bank)


def _only(replay, row: int, env: int, side: int):
    """The replay with a single sampleable transition."""
    num_envs = replay.rows.reward.shape[1]
    slot = jnp.array([(row * num_envs + env) * 2 + side], jnp.int32)
    return replay.replace(tree=sum_tree_set(jnp.zeros_like(replay.tree), slot, jnp.ones((1,))))


def _stored_obs(fns, bank, rows, row, env):
    """Reference: rebuild the observation of a stored row by hand."""
    from agents.train import _ObsState

    clip = fns_config(fns).belief_clip
    heights = bank.get(int(rows.map_id[row, env]), int(rows.augmentation[row, env])).heights
    belief = rows.belief[row, env].astype(jnp.float32) / (127.0 / clip)
    return observe(_ObsState(heights, belief, rows.position[row, env].astype(jnp.int32),
                             rows.rotation[row, env].astype(jnp.int32)), fns.env_params)


def _reference_n_step(rows, row, env, n, gamma):
    """Independent n-step return along the taken actions: stop at a terminal or before a timeout."""
    ret, discount, k = 0.0, 1.0, 0
    while k < n:
        if bool(rows.truncated[row + k, env]):
            break  # its next state (the final one) is not stored: bootstrap at row + k
        ret += discount * float(rows.reward[row + k, env])
        discount *= gamma
        k += 1
        if bool(rows.terminated[row + k - 1, env]):
            return ret, 0.0, row + k
    return ret, discount, row + k


def test_collision_free_stores_illegal_then_legal(collision_free_fns, bank):
    """Figure 9: (s, a_illegal, r=-1, terminal) and (s, a_taken, r, s') share the stored s."""
    fns = collision_free_fns
    config = fns_config(fns)
    ts = _collect(fns, 60)
    rows, replay = ts.replay.rows, ts.replay
    newest = int(replay.ptr) - 1
    collision = np.asarray(rows.collision[: newest - config.n_step])
    assert collision.any(), "random exploration on 4 envs should hit a border within 60 steps"
    assert not np.asarray(rows.terminated).any(), "collision-free training never terminates"
    candidates = np.argwhere(collision & ~np.asarray(rows.truncated[: newest - config.n_step]))
    r, b = map(int, candidates[0])
    assert int(rows.action[r, b]) != int(rows.illegal_action[r, b])
    # Both transitions of that row are in the PER, the illegal one with the max priority.
    assert float(replay.priority[r, b, 1]) == float(replay.max_priority) > 0
    assert float(replay.priority[r, b, 0]) > 0
    quiet = np.argwhere(~collision)[0]
    assert float(replay.priority[quiet[0], quiet[1], 1]) == 0.0

    key = jax.random.PRNGKey(1)
    illegal = fns.sample(key, _only(replay, r, b, 1), jnp.float32(1.0))
    assert np.all(np.asarray(illegal.action) == int(rows.illegal_action[r, b]))
    np.testing.assert_array_equal(np.asarray(illegal.ret), -1.0)
    np.testing.assert_array_equal(np.asarray(illegal.discount), 0.0)
    assert np.all(np.asarray(illegal.weight) > 0)

    legal = fns.sample(key, _only(replay, r, b, 0), jnp.float32(1.0))
    ret, discount, boot = _reference_n_step(rows, r, b, config.n_step, config.gamma)
    assert np.all(np.asarray(legal.action) == int(rows.action[r, b]))
    np.testing.assert_allclose(np.asarray(legal.ret), ret, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(legal.discount), discount, rtol=1e-5)
    assert discount > 0
    # Same stored state s; the legal one bootstraps at the stored s_{t+k}.
    np.testing.assert_array_equal(np.asarray(illegal.obs[0]), np.asarray(legal.obs[0]))
    np.testing.assert_allclose(np.asarray(legal.obs[0]), np.asarray(_stored_obs(fns, bank, rows, r, b)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(legal.next_obs[0]), np.asarray(_stored_obs(fns, bank, rows, boot, b)), atol=1e-6)


def test_n_step_return_and_timeouts_not_terminal(collision_free_fns, bank):
    """n-step returns follow the taken actions; episodes cut by max_steps bootstrap (not terminal)."""
    fns = collision_free_fns
    config = fns_config(fns)
    ts = _collect(fns, 30)
    rows, replay = ts.replay.rows, ts.replay
    truncated = np.asarray(rows.truncated[:, 0])
    assert truncated[:30].sum() == 5 and not np.asarray(rows.terminated).any()
    gamma = config.gamma
    reward = np.asarray(rows.reward[:, 0], np.float64)
    end = int(np.nonzero(truncated)[0][1])  # last row of the 2nd episode (row 11)
    assert end == 11
    # Its transition's next state (the final state) is not stored: never sampled.
    assert float(replay.priority[end, 0, 0]) == 0.0
    key = jax.random.PRNGKey(0)
    # A row in the middle of an episode: full 3-step return, bootstrap gamma^3 at row + 3.
    start = end - 5
    batch = fns.sample(key, _only(replay, start, 0, 0), jnp.float32(1.0))
    expected = reward[start] + gamma * reward[start + 1] + gamma**2 * reward[start + 2]
    np.testing.assert_allclose(np.asarray(batch.ret), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.discount), gamma**3, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.next_obs[0]), np.asarray(_stored_obs(fns, bank, rows, start + 3, 0)), atol=1e-6)
    # Two rows before the timeout: the return is cut at the last stored state, NOT terminal.
    near = end - 2
    batch = fns.sample(key, _only(replay, near, 0, 0), jnp.float32(1.0))
    np.testing.assert_allclose(np.asarray(batch.ret), reward[near] + gamma * reward[near + 1], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.discount), gamma**2, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.next_obs[0]), np.asarray(_stored_obs(fns, bank, rows, end, 0)), atol=1e-6)
    # The newest row waits for its successor before it can be sampled.
    assert np.all(np.asarray(replay.priority[int(replay.ptr) - 1, :, 0]) == 0.0)


def test_terminate_mode_stores_terminal_collisions(bank):
    config = tiny(collision_free=False, exploration_off_step=0, theta_final=1.0, n_step=3)
    fns = _make(config, bank)
    ts = _collect(fns, 60)
    rows, replay = ts.replay.rows, ts.replay
    terminated = np.asarray(rows.terminated[: int(replay.ptr) - 1])
    assert terminated.any() and not np.asarray(rows.collision).any()
    r, b = map(int, np.argwhere(terminated)[0])
    assert float(rows.reward[r, b]) == -1.0
    batch = fns.sample(jax.random.PRNGKey(0), _only(replay, r, b, 0), jnp.float32(1.0))
    np.testing.assert_array_equal(np.asarray(batch.discount), 0.0)
    np.testing.assert_allclose(np.asarray(batch.ret), -1.0)


def test_staggered_starts_truncate_the_first_episodes_at_different_times(bank):
    config = tiny(stagger_starts=True, max_steps=40, num_envs=8, iterations_per_chunk=20)
    fns = _make(config, bank)
    ts = fns.init(jax.random.PRNGKey(3))
    elapsed = np.asarray(ts.env_state.step)
    assert elapsed.min() >= 0 and elapsed.max() < 40 and len(set(elapsed.tolist())) > 4
    np.testing.assert_array_equal(np.asarray(_make(tiny(max_steps=40, num_envs=8), bank).init(
        jax.random.PRNGKey(3)).env_state.step), 0)  # off: every env starts a fresh episode
    for _ in range(40 // config.iterations_per_update):
        ts, _ = fns.block(ts, False)
    rows = ts.replay.rows
    truncated = np.asarray(rows.truncated[:40])
    for env in range(8):  # the first episode ends after 40 - elapsed steps, as a timeout (not terminal)
        assert np.argmax(truncated[:, env]) == 40 - elapsed[env] - 1
    assert not np.asarray(rows.terminated).any()


def test_sampling_frequencies_follow_priorities(collision_free_fns):
    """The trainer's PER draws slot i with P(i) = p_i / sum p (stratified sum tree) and eq. 22 weights."""
    fns = collision_free_fns
    replay = _collect(fns, 20).replay
    stored = np.argwhere(np.asarray(replay.priority) > 0)[:4]  # four sampleable (row, env, kind)
    assert len(stored) == 4
    num_envs = replay.rows.reward.shape[1]
    slots = jnp.asarray([(r * num_envs + e) * 2 + k for r, e, k in stored], jnp.int32)
    p = np.array([1.0, 2.0, 3.0, 6.0])
    replay = replay.replace(tree=sum_tree_set(jnp.zeros_like(replay.tree), slots, jnp.asarray(p, jnp.float32)))
    keys = jax.random.split(jax.random.PRNGKey(7), 40)
    batches = jax.vmap(fns.sample, in_axes=(0, None, None))(keys, replay, jnp.float32(1.0))
    drawn = np.asarray(batches.row) * (2 * num_envs) + np.asarray(batches.column)  # (40, M) slots
    np.testing.assert_array_equal(drawn, np.asarray(batches.slot))
    freq = np.array([(drawn == int(s)).mean() for s in slots])
    assert freq.sum() == 1.0  # only sampleable slots are drawn
    np.testing.assert_allclose(freq, p / p.sum(), atol=0.03)
    # beta = 1: w = (N P)^-1 / max over the batch = p_min(batch) / p.
    prio = dict(zip(np.asarray(slots).tolist(), p))
    weights = np.asarray(batches.weight)
    for b in range(3):
        pb = np.array([prio[int(s)] for s in drawn[b]])
        np.testing.assert_allclose(weights[b], pb.min() / pb, rtol=1e-5)


def test_rank_mode_runs_a_chunk_and_reranks(bank):
    """per_scheme='rank': leaves are rank^-alpha of |delta| after a re-rank, 0 where not sampleable."""
    config = tiny(lr=1e-3, learning_starts=32, iterations_per_chunk=20, per_scheme="rank", rank_every=4)
    fns = _make(config, bank)
    ts, metrics = fns.chunk(fns.init(jax.random.PRNGKey(0)))
    assert int(ts.updates) > 8 and np.isfinite(summarize_chunk(metrics)["loss"])
    assert fns.train_block._cache_size() == 1 and fns.rerank._cache_size() == 1
    replay = ts.replay
    leaves = np.asarray(replay.priority).reshape(-1)
    abs_td = np.asarray(replay.abs_td)
    np.testing.assert_array_equal(leaves == 0, abs_td == -np.inf)  # exactly the unsampleable slots are 0
    ranked = np.isfinite(abs_td)
    assert ranked.sum() > 10, "trained-on items get a finite |delta|"
    # Between re-ranks leaves are rank values k^-alpha or the rank-1 value of new items.
    values = np.asarray(jnp.arange(1, leaves.size + 1, dtype=jnp.float32) ** -config.priority_alpha)
    assert np.isin(leaves[leaves > 0], values).all()
    assert len(np.unique(leaves[leaves > 0])) > 10, "a re-rank gave distinct ranks"
    # An explicit re-rank: leaves are the ranking of abs_td, larger |delta| -> larger priority.
    reranked = fns.rerank(ts).replay
    leaves = np.asarray(reranked.priority).reshape(-1)
    np.testing.assert_array_equal(leaves, np.asarray(rank_leaf_values(reranked.abs_td, config.priority_alpha)))
    order = np.argsort(-abs_td[ranked], kind="stable")
    assert np.all(np.diff(leaves[ranked][order]) <= 0)
    assert float(reranked.tree[1]) == pytest.approx(float(leaves.sum()), rel=1e-5)


# ---------------------------------------------------------------------------
# Training chunks
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def train_fns(bank):
    return _make(tiny(lr=1e-3, learning_starts=32, iterations_per_chunk=20, target_update_period=20), bank)


def test_chunk_compiles_once_and_lowers_the_loss(train_fns):
    fns = train_fns
    ts = fns.init(jax.random.PRNGKey(0))
    losses = []
    for _ in range(5):
        ts, metrics = fns.chunk(ts)
        losses.append(summarize_chunk(metrics)["loss"])
    # Both block functions compiled exactly once (the warm-up one and the learning one).
    assert fns.act_block._cache_size() == 1 and fns.train_block._cache_size() == 1
    assert int(ts.updates) > 0 and np.isfinite(losses[-1])
    assert losses[-1] < losses[1], losses


def test_resume_is_bitwise_exact(train_fns, tmp_path):
    fns = train_fns
    straight = fns.init(jax.random.PRNGKey(3))
    for _ in range(3):
        straight, _ = fns.chunk(straight)
    straight = jax.device_get(straight)

    interrupted = fns.init(jax.random.PRNGKey(3))
    interrupted, _ = fns.chunk(interrupted)
    path = save_checkpoint(tmp_path, interrupted, {"iteration": 20}, tag=20)
    del interrupted
    template = fns.init(jax.random.PRNGKey(99))  # any state of the right structure
    restored, meta = load_checkpoint(path, template)
    assert meta == {"iteration": 20}
    resumed = jax.device_put(restored)
    for _ in range(2):
        resumed, _ = fns.chunk(resumed)
    resumed = jax.device_get(resumed)
    flat_a, tree_a = jax.tree_util.tree_flatten(straight)
    flat_b, tree_b = jax.tree_util.tree_flatten(resumed)
    assert tree_a == tree_b
    for a, b in zip(flat_a, flat_b):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_two_seeds_under_vmap(train_fns):
    fns = train_fns
    config = fns_config(fns)
    states = fns.init_seeds(jax.random.split(jax.random.PRNGKey(0), 2))
    states, metrics = fns.chunk_seeds(states)
    states, metrics = fns.chunk_seeds(states)
    assert metrics["epsilon"].shape == (2, config.iterations_per_chunk)
    assert np.asarray(states.updates).tolist() == [int(states.updates[0])] * 2 and int(states.updates[0]) > 0
    params = states.variables["params"]
    leaf = jax.tree.leaves(params)[0]
    assert leaf.shape[0] == 2 and not np.array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))


@pytest.mark.slow
def test_dddqn_variant_runs(bank):
    config = tiny(algorithm="dddqn", priority="q_normalised", iterations_per_chunk=20, learning_starts=32,
                  exploration="entropy", collision_free=False)
    fns = make_train(config, bank)
    ts = fns.init(jax.random.PRNGKey(0))
    ts, metrics = fns.chunk(ts)
    ts, metrics = fns.chunk(ts)
    summary = summarize_chunk(metrics)
    assert np.isfinite(summary["loss"]) and summary["updates_in_chunk"] > 0
    assert "spectral" not in ts.variables


@pytest.mark.slow
def test_short_run_beats_random_policy(tmp_path):
    """A few minutes of training on the small map: the greedy agent finds more litter than random."""
    from agents.policies import q_policy, random_policy, with_breaker
    from agents.train import GreedyQ
    from experiments.evaluate import evaluate
    from mapping_jax.maps import shipped_split

    config = get_config("cpu", env_preset="small", reward_l=1.0, reward_h=25.0, total_env_steps=120_000,
                        buffer_size=60_000, learning_starts=5_000, theta_decay_steps=60_000,
                        exploration_off_step=100_000, eval_every_env_steps=0)
    train_maps, val_maps = shipped_split(config.env_params())
    fns = make_train(config, train_maps)
    ts = fns.init(jax.random.PRNGKey(0))
    for _ in range(config.num_chunks):
        ts, _ = fns.chunk(ts)
    params = config.eval_env_params()
    steps = 200
    agent = evaluate(with_breaker(q_policy(GreedyQ(fns.network), ts.variables)), params, val_maps,
                     episodes=20, steps=steps, seed=0)
    rand = evaluate(random_policy(), params, val_maps, episodes=20, steps=steps, seed=0)
    assert agent.row(steps)["mean"] > rand.row(steps)["mean"]
