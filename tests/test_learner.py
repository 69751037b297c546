"""The learner (agents.learner) on small envs: exploration, training, resume, seeds, DDDQN, the gridworld.

Most tests train on a 5 x 5 coverage gridworld (a genuinely small env: fast
to compile and run); one runs the mapping env through the learner to check
the Figure-9 storage and the compact-state round trip there.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from agents import exploration
from agents.checkpoint import load_checkpoint, save_checkpoint
from agents.config import ExplorationConfig, OptimiserConfig
from agents.overrides import apply_overrides
from agents.envs import coverage_env, make_env, rollout_returns
from agents.learner import make_optimizer, make_train, policy_variables, summarize_chunk
from agents.policies import greedy_legal
from agents.replay import sum_tree_set
from agents.presets import get_config
from mapping_jax import gridworld as gw

SMALL_LAYOUT = "...../.#.../...../...#./....."
SMALL = gw.parse_layout(SMALL_LAYOUT.replace("/", "\n"))[None]  # (1, 5, 5)


def small_config(*sets: str):
    """The coverage preset shrunk to seconds: the 5 x 5 layout, 4 envs, 20-iteration chunks, 30-step episodes,
    and the policy kept as a moving average of the parameters (as the mapping presets do; training never reads it,
    so the tests share one program with it rather than compile a second one)."""
    base = [f"layout={SMALL_LAYOUT}", "num_envs=4", "env_steps_per_update=4", "iterations_per_chunk=20",
            "learning_starts=32", "buffer_size=800", "batch_size=16", "max_steps=30", "target_update_period=20",
            "decay_steps=400", "off_step=600", "total_env_steps=800", "lr=1e-3", "policy_ema=0.9"]
    return apply_overrides(get_config("coverage"), base + list(sets))


# XLA's optimisation level for the programs these tests run hundreds of times: the suite compiles at level 0
# (conftest), which compiles in half the time but ran the learner's blocks 8x slower.
OPTIMISED = {"xla_backend_optimization_level": 1}


def small_fns(*sets: str):
    config = small_config(*sets)
    return config, make_train(config, coverage_env(config.env, SMALL), compiler_options=OPTIMISED)


def assert_trees_equal(a, b):
    flat_a, tree_a = jax.tree_util.tree_flatten(jax.device_get(a))
    flat_b, tree_b = jax.tree_util.tree_flatten(jax.device_get(b))
    assert tree_a == tree_b
    for x, y in zip(flat_a, flat_b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def trained():
    """Rainbow on the small gridworld: (config, fns), compiled once for the tests below."""
    return small_fns()


# ---------------------------------------------------------------------------
# Exploration (eq. 30)
# ---------------------------------------------------------------------------


def test_entropy_exploration_schedule():
    config = ExplorationConfig(decay_steps=1000, theta_final=0.1, off_step=3000)
    h0 = 32 * 32 * math.log(2.0)
    eps = lambda t, h: float(exploration.epsilon(config, h0, jnp.int32(t), jnp.float32(h)))
    # eps = 1 on a fresh map at t = 0, theta / H on a partly explored one.
    assert eps(0, h0) == pytest.approx(1.0, rel=1e-6)
    assert eps(0, 2 * h0) == pytest.approx(0.5, rel=1e-6)
    assert eps(0, 0.5 * h0) == 1.0  # clipped
    # theta decays exponentially: x0.1 after 1000 steps, x0.01 after 2000.
    assert float(exploration.theta(config, h0, jnp.int32(1000))) == pytest.approx(0.1 * h0, rel=1e-5)
    assert float(exploration.theta(config, h0, jnp.int32(2000))) == pytest.approx(0.01 * h0, rel=1e-5)
    assert eps(1000, h0) == pytest.approx(0.1, rel=1e-5)
    # Less entropy left -> more exploration at the same time.
    many = exploration.epsilon(config, h0, jnp.int32(1500), jnp.array([h0, 0.5 * h0, 0.1 * h0], jnp.float32))
    assert np.all(np.diff(np.asarray(many)) > 0)
    # Off from off_step on; None = never.
    assert eps(2999, 0.01 * h0) > 0 and eps(3000, 0.01 * h0) == 0.0
    never = ExplorationConfig(decay_steps=1000, theta_final=0.1, off_step=None)
    assert float(exploration.epsilon(never, h0, jnp.int32(5000), jnp.float32(1e-3))) > 0
    linear = ExplorationConfig(mode="linear", decay_steps=100, eps_start=1.0, eps_final=0.2)
    assert float(exploration.epsilon(linear, h0, jnp.int32(50), jnp.float32(h0))) == pytest.approx(0.6)


def test_learning_rate_is_constant_or_cosine_decayed_to_lr_final():
    """Adam's step on a constant gradient is about -lr: read the schedule off the updates."""
    grads = {"w": jnp.ones(3)}

    def steps(optimiser, n=12, total_updates=10):
        optimizer, params = make_optimizer(optimiser, total_updates), {"w": jnp.zeros(3)}
        state, out = optimizer.init(params), []
        for _ in range(n):
            update, state = optimizer.update(grads, state, params)
            out.append(-float(update["w"][0]))
        return np.array(out), state

    constant, state = steps(OptimiserConfig(lr=1e-3, max_grad_norm=10.0))
    np.testing.assert_allclose(constant, 1e-3, rtol=1e-3)
    plain = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(1e-3)).init({"w": jnp.zeros(3)})
    assert jax.tree.structure(state) == jax.tree.structure(plain)  # checkpoints of constant-lr runs still load
    decayed, _ = steps(OptimiserConfig(lr=1e-3, lr_final=1e-4, max_grad_norm=10.0))
    np.testing.assert_allclose(decayed[[0, 5, 10, 11]], [1e-3, 5.5e-4, 1e-4, 1e-4], rtol=1e-3)
    assert np.all(np.diff(decayed[:11]) < 0)
    with pytest.raises(ValueError, match="lr_final must be in"):
        OptimiserConfig(lr=1e-3, lr_final=2e-3)


# ---------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------


def test_chunk_compiles_once_and_lowers_the_loss(trained):
    config, fns = trained
    ts = fns.init(jax.random.PRNGKey(0))
    losses = []
    for _ in range(6):
        ts, metrics = fns.chunk(ts)
        losses.append(summarize_chunk(metrics, fns.env.episode_metrics)["loss"])
    assert fns.act_block._cache_size() == 1 and fns.train_block._cache_size() == 1
    assert int(ts.updates) == 6 * 20 - 7 and np.isfinite(losses[-1])  # 7 iterations of 4 envs fill 32 rows
    assert losses[-1] < losses[1], losses
    assert "spectral" not in ts.variables  # the shallow torso has no spectral norm state


def test_compiler_options_reach_the_programs_a_run_repeats(trained):
    """`make_train(compiler_options=...)` goes to init and the blocks (one device) and to init (two devices): an
    option XLA does not know fails each of them, before anything is compiled."""
    _, fns = trained
    ts = fns.init(jax.random.PRNGKey(0))
    bad = {"xla_not_an_option": True}
    for devices in (1, 2):
        config = small_config(f"schedule.devices={devices}")
        built = make_train(config, coverage_env(config.env, SMALL), compiler_options=bad)
        calls = [lambda: built.init(jax.random.PRNGKey(0))] + ([lambda: built.act_block(ts)] if devices == 1 else [])
        for call in calls:
            with pytest.raises(jax.errors.JaxRuntimeError, match="No such compile option: 'xla_not_an_option'"):
                call()


def test_resume_is_bitwise_exact(trained, tmp_path):
    _, fns = trained
    straight = fns.init(jax.random.PRNGKey(3))
    for _ in range(3):
        straight, _ = fns.chunk(straight)
    straight = jax.device_get(straight)

    interrupted, _ = fns.chunk(fns.init(jax.random.PRNGKey(3)))
    path = save_checkpoint(tmp_path, interrupted, {"iteration": 20}, tag=20)
    del interrupted
    restored, meta = load_checkpoint(path, fns.init(jax.random.PRNGKey(99)))  # any state of the right structure
    assert meta == {"iteration": 20}
    resumed = jax.device_put(restored)
    for _ in range(2):
        resumed, _ = fns.chunk(resumed)
    assert straight.average_params is not None  # the moving average resumes too
    assert_trees_equal(straight, resumed)


def test_two_seeds_under_vmap_equal_each_seed_alone(trained):
    config, fns = trained
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    states = fns.init_seeds(keys)
    for _ in range(2):
        states, metrics = fns.chunk_seeds(states)
    assert metrics["epsilon"].shape == (2, config.schedule.iterations_per_chunk)
    assert np.asarray(states.updates).tolist() == [33, 33]
    alone = fns.init(keys[1])
    for _ in range(2):
        alone, _ = fns.chunk(alone)
    leaf = lambda tree: jax.tree.leaves(tree)[0]
    assert not np.array_equal(np.asarray(leaf(states.variables)[0]), np.asarray(leaf(states.variables)[1]))
    # To rounding (the two programs are compiled apart); a step of Adam moves a parameter by about lr = 1e-3.
    np.testing.assert_allclose(np.asarray(leaf(states.variables)[1]), np.asarray(leaf(alone.variables)),
                               rtol=1e-4, atol=1e-4)
    same = np.asarray(states.replay.rows.action[1]) == np.asarray(alone.replay.rows.action)
    assert same.mean() > 0.9  # vmapped convolutions may round differently: a rare greedy action can flip


# DDDQN as the paper trains it on the small map (section 5.1): expected Q, no noise, terminal collisions, rank
# priorities; here with the deep torso and a re-rank every 4 updates. The scan test's config too.
DDDQN_RANK = ("algorithm=dddqn", "collision_free=false", "huber_delta=1.0", "theta_final=1.0", "off_step=none",
              "torso=deep", "scheme=rank", "rank_every=4")


@pytest.fixture(scope="module")
def dddqn():
    return small_fns(*DDDQN_RANK)


def test_dddqn_with_terminal_collisions_and_rank_priorities(dddqn):
    """Collisions end the episode with r = -1; the rank scheme re-ranks every `rank_every` updates."""
    config, fns = dddqn
    ts, _ = fns.chunk(fns.init(jax.random.PRNGKey(0)))
    ts, metrics = fns.chunk(ts)
    summary = summarize_chunk(metrics, fns.env.episode_metrics)
    assert np.isfinite(summary["loss"]) and summary["updates_in_chunk"] == 20
    assert int(ts.updates) == 33 and fns.train_block._cache_size() == 1 and fns.rerank._cache_size() == 1
    rows = ts.replay.rows
    terminated = np.asarray(rows.terminated)
    assert terminated.any() and not np.asarray(rows.collision).any()
    np.testing.assert_array_equal(np.asarray(rows.reward)[terminated], -1.0)
    assert "spectral" in ts.variables  # the deep torso's spectral norm state, updated by the loss
    signal = np.asarray(ts.replay.signal)
    leaves = np.asarray(ts.replay.priority).reshape(-1)
    np.testing.assert_array_equal(leaves == 0, signal == -np.inf)  # exactly the unsampleable slots are 0
    assert np.isfinite(signal).sum() > 10, "trained-on items get a finite signal"
    values = np.asarray(jnp.arange(1, leaves.size + 1, dtype=jnp.float32) ** -config.replay.alpha)
    assert np.isin(leaves[leaves > 0], values).all()  # rank values k^-alpha (or rank 1 for new items)
    assert len(np.unique(leaves[leaves > 0])) > 10, "a re-rank gave distinct ranks"


def test_a_chunk_as_one_lax_scan_equals_the_host_loop(dddqn):
    """The accelerator form of a chunk (`make_train(scan=True)`), re-ranks included, run on the CPU."""
    config, loop = dddqn
    scanned = make_train(config, coverage_env(config.env, SMALL), scan=True, compiler_options=OPTIMISED)
    ts, _ = loop.chunk(loop.init(jax.random.PRNGKey(0)))  # the first chunk starts before learning: host loop
    copy = lambda tree: jax.tree.map(jnp.copy, tree)
    a, metrics_a = loop.chunk(copy(ts))
    b, metrics_b = scanned.chunk(copy(ts))
    assert scanned.train_block._cache_size() == 0 and scanned.rerank._cache_size() == 0  # it ran as one scan
    assert int(a.updates) == int(b.updates) == 33
    for name in metrics_a:
        np.testing.assert_allclose(np.asarray(metrics_a[name]), np.asarray(metrics_b[name]), rtol=1e-4, atol=1e-6)
    for x, y in zip(jax.tree.leaves((a.variables, a.replay)), jax.tree.leaves((b.variables, b.replay)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)


def test_policy_ema_is_a_moving_average_that_training_does_not_read(trained, tmp_path, monkeypatch):
    """optimiser.policy_ema = 0.9: after each learning block the average moves towards the online parameters by
    1 - 0.9^updates_per_iteration; a block given another average trains exactly as before (nothing but the average
    reads it); a run directory's saved policy and its validation use the average (`learner.policy_variables`).
    The gridworld has no validation maps, so the run is handed a stand-in and `validate` records what it is given."""
    import agents.runs
    from agents.checkpoint import load_latest
    from agents.runs import load_run, train

    config, fns = trained
    keep = 0.9 ** config.schedule.updates_per_iteration
    host = lambda tree: jax.tree.map(np.asarray, jax.device_get(tree))
    copy = lambda tree: jax.tree.map(jnp.copy, tree)  # the blocks donate their input
    ts, _ = fns.chunk(fns.init(jax.random.PRNGKey(0)))  # learning starts inside the first chunk
    for _ in range(3):
        before = host(ts.average_params)
        other = copy(ts).replace(average_params=jax.tree.map(lambda a: a + 1.0, ts.average_params))
        ts, metrics = fns.train_block(ts)
        other, other_metrics = fns.train_block(other)
        after, online = host(ts.average_params), host(ts.variables["params"])
        for a, b, p in zip(jax.tree.leaves(after), jax.tree.leaves(before), jax.tree.leaves(online), strict=True):
            np.testing.assert_allclose(a, keep * b + (1 - keep) * p, rtol=1e-5, atol=1e-7)
        assert_trees_equal(ts.replace(average_params=None), other.replace(average_params=None))
        assert_trees_equal(metrics, other_metrics)
    assert policy_variables(ts)["params"] is ts.average_params
    assert policy_variables(ts.replace(average_params=None)) is ts.variables  # policy_ema=None: the online ones

    validated = []

    def record_validation(config, apply_fn, variables, maps):
        validated.append(host(variables))
        row = dict(mean=0.0, percent=0.0)
        return dict(after_50=row, end=row)

    training_maps = agents.runs.training_maps
    monkeypatch.setattr(agents.runs, "training_maps", lambda config: (training_maps(config)[0], "validation maps"))
    monkeypatch.setattr("agents.evaluation.validate", record_validation)
    run = tmp_path / "run"
    train(small_config("total_env_steps=160"), run, resuming=False, progress=False)  # two chunks
    state_shape = jax.eval_shape(fns.init, jax.random.PRNGKey(0))
    saved, _, _ = load_latest(run / "checkpoints", state_shape)
    _, _, policy = load_run(run)
    assert len(validated) == 1  # the final validation (the small config validates nothing on the way)
    for a, b, v in zip(jax.tree.leaves(policy), jax.tree.leaves(policy_variables(saved)), jax.tree.leaves(validated[0]),
                       strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
        np.testing.assert_array_equal(v, b)
    assert not np.array_equal(jax.tree.leaves(policy)[0], jax.tree.leaves(saved.variables)[0])


def test_a_run_records_what_it_ran_on_and_warns_when_resumed_elsewhere(tmp_path, monkeypatch, capsys):
    """environment.jsonl gains a line at each start and resume (`agents.provenance`); resuming on other software
    or hardware says what changed. A time budget that is up at once: each start saves its state untrained."""
    import agents.runs
    from agents.runs import ENVIRONMENT_FILE, train

    config, run = small_config(), tmp_path / "run"
    lines = lambda: [json.loads(line) for line in (run / ENVIRONMENT_FILE).read_text().splitlines()]
    train(config, run, resuming=False, progress=False, minutes=1e-9)
    (first,) = lines()
    assert first["env_steps"] == 0 and first["packages"]["jax"] == jax.__version__
    assert first["device_count"] == jax.device_count() and "warning" not in capsys.readouterr().out
    elsewhere = {k: v for k, v in first.items() if k not in ("env_steps", "started")} | {"cpu": "another CPU"}
    monkeypatch.setattr(agents.runs, "environment", lambda: elsewhere)
    train(config, run, resuming=True, progress=False, minutes=1e-9)
    assert [line["env_steps"] for line in lines()] == [0, 0]
    assert lines()[1]["cpu"] == "another CPU"
    out = capsys.readouterr().out
    assert f"resumed on other software or hardware than the run started on (cpu {first['cpu']!r} -> 'another CPU')" in out


def test_staggered_starts_truncate_the_first_episodes_at_different_times(trained):
    """Only `init` differs from the base config (its act program is the `trained` one's)."""
    config, fns = small_fns("stagger_starts=true")
    ts = fns.init(jax.random.PRNGKey(3))
    elapsed = np.asarray(ts.env_state.step)
    assert elapsed.min() >= 0 and elapsed.max() < 30 and len(set(elapsed.tolist())) == 4
    assert not np.asarray(trained[1].init(jax.random.PRNGKey(3)).env_state.step).any()  # off: all start fresh
    for _ in range(30):
        ts, _ = fns.act_block(ts)
    rows = ts.replay.rows
    truncated = np.asarray(rows.truncated[:30])
    for env in range(4):  # the first episode is cut after 30 - elapsed steps, as a timeout (not terminal)
        assert np.argmax(truncated[:, env]) == 30 - elapsed[env] - 1
    assert not np.asarray(rows.terminated).any()  # collision-free: nothing ends an episode but the clock


def test_gridworld_coverage_is_learned_within_seconds(trained):
    """Greedy Q (legal actions only) after 50 chunks of the base config (4k env steps, 993 updates, the
    `trained` programs: nothing new to compile) covers the small layout better than random moves: 12.9
    entropy units against 7.8 in 20 steps (64 episodes; the untrained network's greedy policy: 3.0). After
    40 chunks the seeds were still apart (seeds 0, 1, 2: 2.8, 5.3 and 4.7 above random on one machine,
    5.7, 5.4 and 5.5 on another), so the test trains a little longer than that. Fragile: the same seed with
    initial weights a rounding error apart (init compiled at level 0) ended below random (6.7 against 7.8),
    and after 50 chunks seeds 0-5 were 5.2, 5.0, 5.5, 0.2, 2.9 and 4.0 above random (one machine)."""
    _, fns = trained
    ts = fns.init(jax.random.PRNGKey(0))
    for _ in range(50):
        ts, _ = fns.chunk(ts)
    assert int(ts.updates) == 50 * 20 - 7
    env = fns.env
    greedy = lambda key, obs, legal: greedy_legal(fns.greedy_q(ts.variables, obs[None])[0], legal)
    random = lambda key, obs, legal: jax.random.choice(key, 4, p=legal / legal.sum())
    steps = 20  # fewer than the 23 free cells: coverage needs a plan
    learned = float(rollout_returns(env, greedy, jax.random.key(1), 64, steps).mean())
    baseline = float(rollout_returns(env, random, jax.random.key(1), 64, steps).mean())
    assert learned > baseline + 3.0, (learned, baseline)  # entropy units: cells newly visited x 0.8


# ---------------------------------------------------------------------------
# The mapping env through the learner
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mapping_replay():
    """(config, env, fns, ts): the tiny mapping preset on 2 random maps after 15 blocks of random acting."""
    from mapping_jax.maps.bank import MapBank

    config = apply_overrides(get_config("tiny"), ["iterations_per_chunk=20", "theta_final=1.0", "off_step=none",
                                                  "max_steps=6", "buffer_size=400"])
    params = config.env.params()
    lo, hi = params.height_range
    heights = np.random.default_rng(0).integers(lo, hi + 1, (2,) + params.grid_shape[:2])
    env = make_env(config.env, MapBank(jnp.asarray(heights, jnp.int32)))
    fns = make_train(config, env)
    ts = fns.init(jax.random.PRNGKey(0))
    for _ in range(15):
        ts, _ = fns.act_block(ts)
    return config, env, fns, ts


def test_mapping_env_stores_illegal_then_legal_and_rebuilds_observations(mapping_replay):
    """Figure 9 on the real env: (s, a_illegal, r = -1, terminal) and (s, a_taken, r, s') share the stored s."""
    config, _, fns, ts = mapping_replay
    rows, replay = ts.replay.rows, ts.replay
    collision = np.asarray(rows.collision[:-config.replay.n_step])
    assert collision.any(), "random exploration on 4 envs should hit a border within 15 steps"
    assert not np.asarray(rows.terminated).any(), "collision-free training never terminates"
    r, b = map(int, np.argwhere(collision)[0])
    assert float(replay.priority[r, b, 1]) == float(replay.max_priority) > 0
    slot = (r * config.schedule.num_envs + b) * 2
    only = lambda kind: replay.replace(tree=sum_tree_set(jnp.zeros_like(replay.tree), jnp.array([slot + kind]), jnp.ones(1)))
    key = jax.random.PRNGKey(1)
    illegal, legal = fns.sample(key, only(1), jnp.float32(1.0)), fns.sample(key, only(0), jnp.float32(1.0))
    np.testing.assert_array_equal(np.asarray(illegal.action), int(rows.illegal_action[r, b]))
    np.testing.assert_array_equal(np.asarray(illegal.ret), -1.0)
    np.testing.assert_array_equal(np.asarray(illegal.discount), 0.0)
    np.testing.assert_array_equal(np.asarray(legal.action), int(rows.action[r, b]))
    np.testing.assert_array_equal(np.asarray(illegal.obs[0]), np.asarray(legal.obs[0]))
    assert np.all(np.asarray(legal.discount) > 0) and int(rows.state.map_id[r, b]) in (0, 1)


def test_mirrored_replay_samples_the_same_transitions_each_mirrored(mapping_replay):
    """replay.mirror: the batch of the same key holds the same items, each mapped by one mirror of the map."""
    from agents.symmetry import MIRRORS, mirror_observation, mirrored_actions

    config, env, fns, ts = mapping_replay
    mirrored = make_train(apply_overrides(config, ["mirror=true"]), env)
    key, beta = jax.random.PRNGKey(5), jnp.float32(0.5)
    plain, batch = fns.sample(key, ts.replay, beta), mirrored.sample(key, ts.replay, beta)
    for field in ("ret", "discount", "weight", "slot"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, field)), np.asarray(getattr(plain, field)))
    table, used = mirrored_actions(config.env.params().action_set), set()
    for i in range(config.replay.batch_size):
        g = next(g for g in range(len(MIRRORS))
                 if np.array_equal(mirror_observation(plain.obs[i:i + 1], g)[0], batch.obs[i]))
        np.testing.assert_array_equal(mirror_observation(plain.next_obs[i:i + 1], g)[0], batch.next_obs[i])
        assert int(batch.action[i]) == table[g, int(plain.action[i])]
        used.add(g)
    assert len(used) > 1


def test_mirrored_exploration_acts_on_the_mirror_averaged_q(mapping_replay):
    """exploration.mirrored: with exploration off, each training env takes the argmax of Q averaged over the map's
    mirrors (`agents.symmetry.MirroredQ`), not that of the plain Q."""
    from agents.symmetry import MirroredQ

    config, env, _, _ = mapping_replay
    config = apply_overrides(config, ["off_step=1", "num_envs=16", "mirrored=true"])
    fns = make_train(config, env)
    ts = fns.init(jax.random.PRNGKey(2))
    ts = ts.replace(env_steps=jnp.int32(10))  # past off_step: no epsilon, no acting noise
    obs = jax.vmap(env.observe)(ts.env_state)
    best = lambda q_fn: np.argmax(np.asarray(q_fn(ts.variables, obs)), axis=-1)
    mirrored, plain = best(MirroredQ(fns.greedy_q, config.env.params().action_set)), best(fns.greedy_q)
    rows = fns.act_block(ts)[0].replay.rows  # (act_block donates ts)
    np.testing.assert_array_equal(np.where(rows.collision[0], rows.illegal_action[0], rows.action[0]), mirrored)
    assert not np.array_equal(mirrored, plain), "the mirror average should change some first move"


def test_mirror_switches_on_an_env_without_mirrors_are_refused_by_name(mapping_replay):
    """An env that knows no mirrors (LearnerEnv.mirror / mirror_q None) makes the switches an error of ours."""
    config, env, _, _ = mapping_replay
    bare = env._replace(mirror=None, mirror_q=None)
    with pytest.raises(ValueError, match=r"^replay.mirror and exploration.mirrored need the env's mirrors"):
        make_train(apply_overrides(config, ["mirror=true", "mirrored=true"]), bare)
    with pytest.raises(ValueError, match=r"^exploration.mirrored needs the env's mirrors"):
        make_train(apply_overrides(config, ["mirrored=true"]), env._replace(mirror_q=None))


def test_demo_envs_act_by_the_planner_and_renew_its_carry_each_episode():
    """exploration.demo_envs = 2: the first two envs take the planner's best action (its score is the maximum of
    `planner_scores` at the state acted in), the others the network's; the expert's per-episode carry is the
    planner's for the current episode after episodes end; the log counts the network's envs only."""
    from agents.planner import planner_scores
    from mapping_jax.maps.bank import MapBank

    config = apply_overrides(get_config("tiny"), ["max_steps=5", "buffer_size=400", "demo_envs=2",
                                                  "entropy_divisor=inf"])
    params = config.env.params()
    lo, hi = params.height_range
    heights = np.random.default_rng(0).integers(lo, hi + 1, (2,) + params.grid_shape[:2])
    env = make_env(config.env, MapBank(jnp.asarray(heights, jnp.int32)))
    fns = make_train(config, env)
    assert config.schedule.iterations_per_update == 1  # one act block = one iteration = one replay row
    ts = fns.init(jax.random.PRNGKey(0))
    scores = jax.jit(jax.vmap(lambda s, c: planner_scores(s, c, params, 2, 0.9)))
    first = lambda tree: jax.tree.map(lambda a: a[:2], tree)
    episodes, priors = 0, {np.asarray(ts.demo_carry.prior_logodds).tobytes()}
    for row in range(7):  # crosses an episode end (5 steps) in every env
        best = np.asarray(scores(first(ts.env_state), ts.demo_carry))  # before the block: it donates ts
        ts, metrics = fns.act_block(ts)
        episodes += int(np.sum(metrics["episodes"]))
        taken = np.asarray(ts.replay.rows.action[row, :2])
        np.testing.assert_allclose(best[np.arange(2), taken], best.max(axis=1), rtol=1e-6)
        renewed = jax.jit(jax.vmap(env.expert(2).init))(first(ts.env_state))
        assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), renewed, ts.demo_carry))
        priors.add(np.asarray(ts.demo_carry.prior_logodds).tobytes())
    assert len(priors) == 2  # the new episodes' maps differ: the carry was renewed
    assert episodes == 2  # the two network envs' episodes ended once each; the demo envs' are not counted
    with pytest.raises(ValueError, match="demo_envs=4 must leave the network some of the num_envs=4"):
        apply_overrides(config, ["demo_envs=4"])
    with pytest.raises(ValueError, match="demo_envs needs an env with an expert"):
        small_fns("demo_envs=1")


def test_mapping_env_rejects_maps_out_of_the_height_range():
    """The learner's env checks its maps where they are handed over (not inside the jitted step)."""
    from mapping_jax.maps.bank import MapBank

    config = get_config("tiny")
    x, y, _ = config.env.params().grid_shape
    too_high = MapBank(jnp.full((1, x, y), 15, jnp.int32).at[0, 0, 0].set(22))
    with pytest.raises(ValueError, match=r"map heights span 15\.\.22 but must lie in 0\.\.13"):
        make_env(config.env, too_high)
    with pytest.raises(ValueError, match="maps are"):
        make_env(config.env, MapBank(jnp.full((1, x + 1, y), 5, jnp.int32)))


@pytest.mark.slow
def test_short_run_beats_random_policy():
    """A few minutes of training on the small mapping preset: the greedy agent finds more litter than random."""
    from agents.evaluation import evaluate
    from agents.policies import q_policy, random_policy, with_breaker
    from agents.runs import GreedyQ
    from mapping_jax.maps import shipped_split

    config = apply_overrides(get_config("cpu"), [
        "env.preset=small", "total_env_steps=120000", "buffer_size=60000", "learning_starts=5000",
        "decay_steps=60000", "off_step=100000", "eval_every_env_steps=none"])
    train_maps, val_maps = shipped_split(config.env.params())
    fns = make_train(config, make_env(config.env, train_maps))
    ts = fns.init(jax.random.PRNGKey(0))
    for _ in range(config.schedule.num_chunks):
        ts, _ = fns.chunk(ts)
    params = config.env.eval_params()
    agent = evaluate(with_breaker(q_policy(GreedyQ(fns.network), ts.variables)), params, val_maps,
                     episodes=20, steps=200, seed=0)
    rand = evaluate(random_policy(), params, val_maps, episodes=20, steps=200, seed=0)
    assert agent.row(200)["mean"] > rand.row(200)["mean"]
