"""The evaluation protocol: common litter, jit == Python loop, shapes, CLI outputs."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.policies import lawn_mower, random_policy
from agents import evaluation as ev
from agents.reports import read_curves_csv, table
from experiments import evaluate as cli
from mapping_jax.env import init_state, step
from mapping_jax.litter import place_litter
from mapping_jax.maps import MapBank
from mapping_jax.observation import observe
from mapping_jax.types import EnvParams

PARAMS = EnvParams.small(grid_shape=(10, 10, 24), n_beams=5, ray_accuracy=(0.9, 0.95, 0.9), litter_count=12)
# One rollout shape for every test, so they share compiled code: 4 episodes (> 3 maps), 7 steps in chunks of 3.
RUN = dict(episodes=4, steps=7, chunk=3, snapshot_steps=(0, 3, 7))


@pytest.fixture(scope="module")
def maps() -> MapBank:
    return MapBank(jnp.asarray(np.random.default_rng(0).integers(3, 14, (3, 10, 10))), augment=False)


def python_loop(policy, params, maps, episodes, steps, seed, start):
    """The protocol written out step by step, without vmap, scan or chunks."""
    params = ev.evaluation_params(params, steps)
    xy = ev.start_xy(start, params)
    act = jax.jit(lambda k, o, s, c: policy.act(k, o, s, c, params))  # jitted one call at a time
    env_step = jax.jit(lambda k, s, a: step(k, s, a, params))

    @jax.jit
    def first_state(key_litter, key_init, heights, map_id):
        state = init_state(heights, place_litter(key_litter, heights, params),
                           jnp.array([xy[0], xy[1], params.altitude]), params, map_id)
        return state, policy.init(key_init, state, params), observe(state, params)

    found = np.zeros((episodes, steps + 1), int)
    positions = np.zeros((episodes, steps + 1, 3), int)
    for i in range(episodes):
        key_litter, key_init, key_rollout = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), i), 3)
        map_id = i % maps.heights.shape[0]
        state, carry, obs = first_state(key_litter, key_init, maps.heights[map_id], map_id)
        positions[i, 0] = np.asarray(state.position)
        for t in range(steps):
            key_act, key_env = jax.random.split(jax.random.fold_in(key_rollout, t))
            action, carry = act(key_act, obs, state, carry)
            obs, state, _, _, _, info = env_step(key_env, state, action)
            found[i, t + 1] = int(info["litter_found"])
            positions[i, t + 1] = np.asarray(state.position)
    return found, positions


@pytest.mark.parametrize("make", [lambda: random_policy(), lambda: lawn_mower(PARAMS)], ids=["random", "lawnmower"])
def test_jit_rollout_equals_python_loop(maps, make):
    policy = make()
    results = ev.evaluate(policy, PARAMS, maps, **RUN, seed=3)  # 3 chunks of 3 steps, the last 2 dropped
    found, positions = python_loop(policy, PARAMS, maps, RUN["episodes"], RUN["steps"], 3, policy.start)
    np.testing.assert_array_equal(results.positions, positions)
    np.testing.assert_array_equal(results.litter_found, found)
    assert len({tuple(p) for p in positions[0]}) > 3  # the agent actually moved


def test_same_seed_same_litter_for_every_agent(maps):
    a = ev.evaluate(random_policy(), PARAMS, maps, **RUN, seed=11)
    b = ev.evaluate(lawn_mower(PARAMS), PARAMS, maps, **RUN, seed=11)
    c = ev.evaluate(random_policy(), PARAMS, maps, **RUN, seed=12)
    np.testing.assert_array_equal(a.litter, b.litter)
    np.testing.assert_array_equal(a.heights, b.heights)
    np.testing.assert_array_equal(a.map_ids, [0, 1, 2, 0])  # episode i plays map i mod N
    np.testing.assert_array_equal(a.heights[3], np.asarray(maps.heights[0]))
    assert np.all(a.litter.sum(axis=(1, 2)) == PARAMS.litter_count)
    assert not np.array_equal(a.litter, c.litter)  # another seed, other litter
    assert not np.array_equal(a.litter[0], a.litter[3])  # same map, other episode: other litter
    # Starts: the policy's own (centre for random, corner (0, 1) for the lawn mower).
    assert tuple(a.positions[0, 0]) == (5, 5, PARAMS.altitude)
    assert tuple(b.positions[0, 0]) == (0, 1, PARAMS.altitude)


def test_results_shapes_and_summary(maps):
    steps, episodes = RUN["steps"], RUN["episodes"]
    r = ev.evaluate(random_policy(), PARAMS, maps, **RUN, seed=0)
    x, y, _ = PARAMS.grid_shape
    assert r.litter_found.shape == r.false_positives.shape == r.entropy.shape == r.discovered.shape == (episodes, steps + 1)
    assert r.positions.shape == (episodes, steps + 1, 3)
    assert r.actions.shape == r.collisions.shape == r.rewards.shape == (episodes, steps)
    assert r.heights.shape == r.litter.shape == (episodes, x, y)
    assert r.beliefs.shape == (episodes, 3, x, y)
    assert np.all(r.beliefs[:, 0] == 0)  # step 0: the prior
    assert np.all(r.entropy[:, 0] == pytest.approx(x * y * np.log(2), rel=1e-6))
    assert np.all(r.entropy[:, -1] < r.entropy[:, 0])
    assert np.all(r.litter_found[:, 0] == 0) and np.all(r.discovered[:, 0] == 0)
    assert not r.collisions.any()  # random picks legal actions
    s = r.summary()
    assert s["steps"] == steps and s["after_50"]["step"] == steps  # 50 > T: clipped
    assert s["end"]["mean"] == pytest.approx(r.litter_found[:, -1].mean())
    assert s["end"]["percent"] == pytest.approx(100 * r.litter_found[:, -1].mean() / PARAMS.litter_count)
    assert s["end"]["min"] == r.litter_found[:, -1].min()
    text = table([r])
    assert "random" in text and f"{s['end']['mean']:.1f}" in text
    long = table([r, dataclasses.replace(r, name="a_run_directory_s0+mirror+breaker")]).splitlines()
    assert len({line.index("|") for line in long if "|" in line}) == 1, "the agents' column fits the longest name"


def test_protocol_forbids_collisions(maps):
    # A policy that always asks for -x: at the x = 0 border it is replaced by a random legal action.
    from agents.policies import MINUS_X, Policy

    always_left = Policy(init=lambda k, s, p: (), act=lambda k, o, s, c, p: (jnp.int32(MINUS_X), c), start=(2, 5))
    r = ev.evaluate(always_left, PARAMS, maps, **RUN, seed=0)
    assert r.collisions.any()
    assert np.all(r.positions[..., 0] >= 0)
    assert np.all(r.actions[r.collisions] != MINUS_X)


def test_load_agent_names_and_errors(tmp_path):
    assert cli.load_agent("lawnmower", PARAMS).start == "corner"
    assert cli.load_agent("greedy+breaker", PARAMS).name == "greedy+breaker"
    assert cli.load_agent("random", PARAMS, breaker=True).name == "random+breaker"
    with pytest.raises(FileNotFoundError, match="neither a built-in"):
        cli.load_agent(str(tmp_path / "missing"), PARAMS)
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(ValueError, match="run directory"):
        cli.load_agent(str(tmp_path / "file.txt"), PARAMS)


def test_a_run_acts_mirrored_as_its_config_or_the_command_line_says(tmp_path):
    """network.mirror_acting picks the greedy Q of `agents.runs.greedy_q`; --mirror on/off overrides it."""
    from agents.checkpoint import save_checkpoint
    from agents.networks import make_network
    from agents.presets import get_config
    from agents.runs import GreedyQ, greedy_q, load_run
    from agents.symmetry import MirroredQ
    from tests.conftest import init_variables

    config = get_config("tiny", network=dict(mirror_acting=True))
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(config.to_json())
    network = make_network(config.network, config.env.params().n_actions)
    save_checkpoint(run / "policy", init_variables(network, config.env.params().obs_shape), {"iteration": 1}, tag=1)
    large = EnvParams.large()
    assert cli.load_agent(str(run), large).name == "run+mirror+breaker"
    assert cli.load_agent(str(run), large, mirror=False).name == "run+breaker"
    assert cli.build_parser().parse_args(["--agent", str(run), "--out", "x", "--mirror", "off"]).mirror == "off"
    _, network, variables = load_run(run)
    assert isinstance(greedy_q(config, network), MirroredQ) and isinstance(greedy_q(config, network, False), GreedyQ)
    obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (1,) + large.obs_shape), jnp.float32)
    obs = obs.at[..., 3].set(-1.0).at[0, 9, 20, 3].set(0.2)  # the agent at cell (8, 19)
    plain, mirrored = GreedyQ(network)(variables, obs), greedy_q(config, network)(variables, obs)
    assert plain.shape == mirrored.shape == (1, large.n_actions) and not np.allclose(plain, mirrored)


def test_cli_writes_metrics_csv_and_plots(tmp_path):
    from PIL import Image

    folder = tmp_path / "maps"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for n in range(2):  # two heat-map images
        Image.fromarray(rng.integers(0, 255, (20, 20)).astype(np.uint8)).save(folder / f"map{n}.png")
    out = tmp_path / "out"
    metrics = cli.main([
        "--compare", "lawnmower", "random", "--preset", "small", "--maps", str(folder),
        "--set", "grid_shape=(10, 10, 24)", "--set", "n_beams=5",
        "--episodes", "2", "--steps", "6", "--seed", "1", "--out", str(out), "--no-progress", "--gif",
    ])
    stored = json.loads((out / "metrics.json").read_text())
    assert stored["config"]["n_maps"] == 2 and stored["config"]["steps"] == 6
    assert stored["config"]["overrides"] == {"grid_shape": [10, 10, 24], "n_beams": 5}
    assert stored["config"]["environment"]["packages"]["jax"] == jax.__version__  # what computed them
    assert set(stored["agents"]) == {"lawnmower", "random"} == set(metrics["agents"])
    assert len(stored["agents"]["random"]["litter_found_end"]) == 2
    csv = (out / "curves_lawnmower.csv").read_text().splitlines()
    assert csv[0].startswith("step,litter_mean") and len(csv) == 1 + 7
    found = read_curves_csv(out / "curves_lawnmower.csv")  # the file read back: (episodes, steps + 1)
    assert found.shape == (2, 7) and found[:, -1].tolist() == stored["agents"]["lawnmower"]["litter_found_end"]
    for name in ("litter_vs_steps.png", "litter_vs_steps_compare.png", "trajectory_random.png",
                 "voxels_lawnmower.png", "episode_random.gif", "table.txt"):
        assert (out / name).stat().st_size > 0, name
