"""Tests for agents.views: what the network sees, read from the observation alone."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest


def _egocentric_numpy(obs: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
    """Literal reading of `egocentric_view` for one obs (and its extra (X, Y) map): loop over view cells."""
    size_x, size_y = obs.shape[0] - 2, obs.shape[1] - 2
    size = max(size_x, size_y) + max(size_x, size_y) % 2
    x, y = np.argwhere(obs[..., 3] > -1)[0] - 1
    outside = np.array([1.0, 0.0, -1.0, -1.0] if extra is None else [1.0, 0.0, -1.0, 0.0, -1.0])

    def cell(i: int, j: int) -> np.ndarray:
        if 0 <= i < size_x and 0 <= j < size_y:
            inside = obs[i + 1, j + 1, :3] if extra is None else np.append(obs[i + 1, j + 1, :3], extra[i, j])
            return np.append(inside, 1.0)
        return outside

    canvas = np.array([[cell(x + di, y + dj) for dj in range(-size, size)] for di in range(-size, size)])
    fine = canvas[size // 2: size // 2 + size, size // 2: size // 2 + size]
    coarse = canvas.reshape(size, 2, size, 2, len(outside)).mean(axis=(1, 3))
    return np.concatenate([fine, coarse], axis=-1)


@pytest.mark.parametrize("preset", ["large", "small"])
def test_egocentric_view_matches_numpy_and_centres_the_agent(preset):
    from agents.views import agent_cell, egocentric_view
    from mapping_jax.env import reset
    from mapping_jax.types import EnvParams
    from tests.conftest import random_bank

    params = EnvParams.preset(preset)
    bank = random_bank(params, n=3)
    obs, state = jax.jit(jax.vmap(lambda k: reset(k, params, bank)))(jax.random.split(jax.random.PRNGKey(4), 5))
    views = np.asarray(jax.jit(egocentric_view)(obs))
    size = params.grid_shape[0] + params.grid_shape[0] % 2
    assert views.shape == (5, size, size, 8)
    for b in range(5):
        np.testing.assert_array_equal(agent_cell(obs[b]), state.position[b, :2])
        np.testing.assert_allclose(views[b], _egocentric_numpy(np.asarray(obs[b])), atol=1e-6)
        x, y = np.asarray(state.position[b, :2])
        np.testing.assert_allclose(views[b, size // 2, size // 2, :3], obs[b, x + 1, y + 1, :3], atol=1e-6)
    extra = jax.random.uniform(jax.random.PRNGKey(5), (5,) + params.grid_shape[:2])
    views = np.asarray(jax.jit(egocentric_view)(obs, extra))
    assert views.shape == (5, size, size, 10)
    for b in range(5):
        np.testing.assert_allclose(views[b], _egocentric_numpy(np.asarray(obs[b]), np.asarray(extra[b])), atol=1e-6)


def test_local_cells_are_the_map_cells_around_the_agent():
    """`local_cells` of an egocentric view: the obs's height, belief and entropy (and extra map) at the agent's
    cell + (di, dj), |di|, |dj| <= r, in that order, the outside values off the map (agents near a border too)."""
    from agents.views import agent_cell, egocentric_view, local_cells
    from mapping_jax.env import reset
    from mapping_jax.types import EnvParams
    from tests.conftest import random_bank

    params, radius = EnvParams.large(), 7
    bank = random_bank(params, n=2)
    obs, _ = jax.jit(jax.vmap(lambda k: reset(k, params, bank)))(jax.random.split(jax.random.PRNGKey(6), 6))
    obs = np.array(obs)
    obs[:, :, :, 3] = -1.0
    cells = [(1, 2), (30, 31), (16, 16), (0, 0), (5, 27), (31, 0)]  # place the agent, some near a border
    for b, (x, y) in enumerate(cells):
        obs[b, x + 1, y + 1, 3] = 0.5
    extra = np.asarray(jax.random.uniform(jax.random.PRNGKey(7), (6, 32, 32)))
    got = np.asarray(jax.jit(local_cells, static_argnums=1)(egocentric_view(jnp.asarray(obs), jnp.asarray(extra)), radius))
    assert got.shape == (6, 15 * 15 * 5)
    for b, (x, y) in enumerate(cells):
        assert tuple(np.asarray(agent_cell(obs[b]))) == (x, y)
        expected = []
        for i in range(x - radius, x + radius + 1):
            for j in range(y - radius, y + radius + 1):
                if 0 <= i < 32 and 0 <= j < 32:
                    expected.append([*obs[b, i + 1, j + 1, :3], extra[b, i, j], 1.0])
                else:
                    expected.append([1.0, 0.0, -1.0, 0.0, -1.0])
        np.testing.assert_allclose(got[b], np.ravel(expected), atol=1e-6)


def test_egocentric_view_is_translation_equivariant():
    """The same surroundings at two absolute places give the same central view."""
    from agents.views import egocentric_view
    from mapping_jax.observation import observe
    from mapping_jax.types import EnvParams, EnvState

    params = EnvParams.large()
    rng = np.random.default_rng(0)
    heights = np.full((32, 32), 5, np.int32)
    belief = np.zeros((32, 32), np.float32)
    patch_h, patch_b = rng.integers(3, 13, (5, 5)), rng.normal(0, 3, (5, 5)).astype(np.float32)
    obs = []
    for x, y in [(6, 9), (20, 17)]:
        h, b = heights.copy(), belief.copy()
        h[x - 2: x + 3, y - 2: y + 3], b[x - 2: x + 3, y - 2: y + 3] = patch_h, patch_b
        state = EnvState(heights=jnp.asarray(h), litter=jnp.zeros((32, 32), bool), belief=jnp.asarray(b),
                         labelled=jnp.zeros((32, 32), bool), discovered=jnp.zeros((32, 32), bool),
                         position=jnp.array([x, y, 14]), rotation=jnp.eye(3, dtype=jnp.int32),
                         step=jnp.int32(0), entropy_sum=jnp.float32(0), n_found=jnp.int32(0),
                         n_false=jnp.int32(0), n_labelled=jnp.int32(0), n_discovered=jnp.int32(0),
                         position_history=-jnp.ones((22, 3), jnp.int32), map_id=jnp.int32(0),
                         augmentation=jnp.int32(0))
        obs.append(observe(state, params))
    views = np.asarray(egocentric_view(jnp.stack(obs)))
    np.testing.assert_array_equal(views[0, 12:21, 12:21, :4], views[1, 12:21, 12:21, :4])
    assert not np.array_equal(views[0, ..., 4:], views[1, ..., 4:])  # the map border is elsewhere


def test_grid_egocentric_view_matches_numpy_and_puts_the_agent_at_the_centre():
    """A literal reading (loop over view cells) on random gridworld states; off the grid is a wall."""
    from agents.views import grid_egocentric_view
    from mapping_jax import gridworld as gw

    params = gw.GridParams()
    bank = jnp.asarray(gw.random_layouts(jax.random.key(1), 3, shape=(5, 7)))
    obs, _ = jax.vmap(lambda k: gw.reset(k, params, bank))(jax.random.split(jax.random.key(2), 4))
    obs = obs.at[..., 1].multiply(jax.random.uniform(jax.random.key(3), obs.shape[:3]))  # entropy varies by cell
    views = np.asarray(jax.jit(grid_egocentric_view)(obs))
    assert views.shape == (4, 9, 13, 3)
    for b in range(4):
        o = np.asarray(obs[b])
        (x, y), = np.argwhere(o[..., 2] == 1.0)
        for i in range(9):
            for j in range(13):
                gx, gy = x + i - 4, y + j - 6
                inside = 0 <= gx < 5 and 0 <= gy < 7
                expected = (o[gx, gy, 0], o[gx, gy, 1], 1.0) if inside else (1.0, 0.0, 0.0)
                np.testing.assert_allclose(views[b, i, j], expected, atol=1e-6)
        assert views[b, 4, 6, 0] == 0.0 and views[b, 4, 6, 2] == 1.0  # the agent's own cell: free, on the grid


def test_value_channel_closed_form():
    """Two depth layers, beliefs on both sides of the L and D thresholds: the channel is the planner's
    remaining value q / l + [not in D] / h (q the posterior of the depth prior and the belief), scaled."""
    from agents.views import value_channel
    from agents.planner import PlannerCarry, remaining_value
    from mapping_jax.litter import litter_prior
    from mapping_jax.observation import observe
    from mapping_jax.types import EnvParams, EnvState

    params = EnvParams.large()
    heights = np.full((32, 32), 9, np.int32)
    heights[:8] = 4  # a valley: the deepest layer
    logodds = np.zeros((32, 32), np.float32)
    logodds[0, :4] = [7.5, 9.5, -9.5, -2.0]  # labelled; labelled and discovered; discovered; neither
    state = EnvState(heights=jnp.asarray(heights), litter=jnp.zeros((32, 32), bool), belief=jnp.asarray(logodds),
                     labelled=jnp.asarray(logodds >= params.litter_logodds),
                     discovered=jnp.asarray(np.abs(logodds) >= params.discovered_logodds),
                     position=jnp.array([16, 16, 14]), rotation=jnp.eye(3, dtype=jnp.int32), step=jnp.int32(0),
                     entropy_sum=jnp.float32(0), n_found=jnp.int32(0), n_false=jnp.int32(0),
                     n_labelled=jnp.int32(0), n_discovered=jnp.int32(0),
                     position_history=-jnp.ones((22, 3), jnp.int32), map_id=jnp.int32(0), augmentation=jnp.int32(0))
    got = np.asarray(jax.jit(lambda s: value_channel(observe(s, params)[None], params)[0])(state))
    prior = np.clip(np.asarray(jax.jit(lambda h: litter_prior(h, params))(jnp.asarray(heights))), 1e-4, 1 - 1e-4)
    q = 1.0 / (1.0 + (1.0 - prior) / prior * np.exp(-logodds))
    expected = np.where(logodds >= params.litter_logodds, 0.0, q) / params.litter_divisor + np.where(
        np.abs(logodds) >= params.discovered_logodds, 0.0, 1.0) / params.entropy_divisor
    scale = 1.0 / params.litter_divisor + 1.0 / params.entropy_divisor
    np.testing.assert_allclose(got, expected / scale, rtol=1e-4, atol=1e-6)
    assert got[0, 1] == 0.0 and got[10, 10] < got[5, 10] <= 1.0  # paid out; the valley is worth more
    carry = PlannerCarry(prior_logodds=jnp.log(prior) - jnp.log1p(-prior), cells=None, log_ratio=None)
    planner = np.asarray(jax.jit(lambda s, c: remaining_value(s, c, params))(state, carry)).reshape(32, 32) / scale
    np.testing.assert_allclose(got, planner, rtol=1e-4, atol=1e-6)


def test_move_and_pose_values_are_the_planners_value_map():
    """After some random moves (beliefs on both sides of the thresholds), each legal move's value read from the
    observation is `agents.planner.value_map` of the true state at the pose the move leads to; illegal moves get 0.
    The same for `pose_values` at the 25 poses within two moves (0 off the map)."""
    from agents.planner import planner_policy, value_map
    from agents.views import move_values, pose_values, square_offsets, value_channel
    from mapping_jax.dynamics import action_table
    from mapping_jax.env import legal_action_mask, reset, step
    from mapping_jax.types import EnvParams
    from tests.conftest import random_bank

    params = EnvParams.large()
    bank = random_bank(params, n=3)

    def roll(key):
        def one(carry, k):
            obs, state = carry
            legal = legal_action_mask(state, params)
            obs, state, *_ = step(k, state, jax.random.choice(k, params.n_actions, p=legal / legal.sum()), params)
            return (obs, state), None
        return jax.lax.scan(one, reset(key, params, bank), jax.random.split(key, 30))[0]

    obs, states = jax.jit(jax.vmap(roll))(jax.random.split(jax.random.PRNGKey(8), 4))
    offsets = square_offsets(2)
    assert offsets.shape == (25, 2) and np.asarray(offsets)[12].tolist() == [0, 0]

    def features(o):
        value = value_channel(o, params)
        return move_values(o, value, params), pose_values(o, value, params, offsets)

    got, around = map(np.asarray, jax.jit(features)(obs))
    assert got.shape == (4, params.n_actions) and around.shape == (4, 25)
    moves = np.asarray(action_table(params)[0][:, :2])
    truth = jax.jit(jax.vmap(lambda s: (value_map(s, planner_policy().init(None, s, params), params),
                                        legal_action_mask(s, params))))
    all_rates, all_legal = map(np.asarray, truth(states))
    for b in range(4):
        state = jax.tree.map(lambda a: a[b], states)
        rates, legal = all_rates[b], all_legal[b]
        targets = np.asarray(state.position[:2]) + moves[legal]
        assert legal.sum() >= 2 and np.any(np.asarray(state.discovered))  # the belief is no longer uniform
        np.testing.assert_allclose(got[b][legal], rates[targets[:, 0] * 32 + targets[:, 1]], rtol=1e-4, atol=1e-6)
        np.testing.assert_array_equal(got[b][~legal], 0.0)
        assert np.ptp(got[b][legal]) > 0  # the moves differ: the test compares something
        poses = np.asarray(state.position[:2]) + np.asarray(offsets)
        inside = np.all((poses >= 0) & (poses < 32), axis=1)
        np.testing.assert_allclose(around[b][inside], rates[poses[inside, 0] * 32 + poses[inside, 1]], rtol=1e-4,
                                   atol=1e-6)
        np.testing.assert_array_equal(around[b][~inside], 0.0)
    with pytest.raises(ValueError, match="move_values, pose_values and the move head need a planar action set"):
        full = EnvParams.large(action_set="full")
        move_values(obs, value_channel(obs, full), full)


def test_move_windows_are_the_cells_around_each_moves_target():
    """`move_windows`: for every move, the view's fine channels at its target cell + (di, dj), |di|, |dj| <= r, in
    that order, the outside values off the map; the window of the move (0, 0) is `local_cells`."""
    from agents.views import egocentric_view, local_cells, move_windows, planar_moves
    from mapping_jax.types import EnvParams

    moves, radius = planar_moves(EnvParams.large()), 2
    obs = np.array(jax.random.uniform(jax.random.PRNGKey(3), (4, 34, 34, 5), minval=-1.0, maxval=1.0))
    obs[..., 3] = -1.0
    cells = [(0, 0), (16, 16), (31, 2), (1, 30)]
    for b, (x, y) in enumerate(cells):
        obs[b, x + 1, y + 1, 3] = 0.5
    extra = np.asarray(jax.random.uniform(jax.random.PRNGKey(7), (4, 32, 32)))
    view = jax.jit(egocentric_view)(jnp.asarray(obs), jnp.asarray(extra))
    got = np.asarray(move_windows(view, moves, radius))
    assert moves.shape == (8, 2) and got.shape == (4, 8, 25 * 5)
    for b, (x, y) in enumerate(cells):
        for a, (dx, dy) in enumerate(moves):
            expected = []
            for i in range(x + dx - radius, x + dx + radius + 1):
                for j in range(y + dy - radius, y + dy + radius + 1):
                    inside = 0 <= i < 32 and 0 <= j < 32
                    expected.append([*obs[b, i + 1, j + 1, :3], extra[b, i, j], 1.0] if inside else
                                    [1.0, 0.0, -1.0, 0.0, -1.0])
            np.testing.assert_allclose(got[b, a], np.ravel(expected), atol=1e-6)
    np.testing.assert_array_equal(move_windows(view, np.zeros((1, 2), np.int32), radius)[:, 0],
                                  local_cells(view, radius))
    with pytest.raises(ValueError, match="move_values, pose_values and the move head need a planar action set"):
        planar_moves(EnvParams.large(action_set="full"))


def test_move_pose_windows_are_the_pose_values_around_each_moves_target():
    """`move_pose_windows` of the 25 `pose_values` within two moves = `pose_values` at target + the 9 offsets
    within one move, computed directly, for every move."""
    from agents.views import move_pose_windows, planar_moves, pose_values, square_offsets, value_channel
    from mapping_jax.env import reset
    from mapping_jax.types import EnvParams
    from tests.conftest import random_bank

    params = EnvParams.large()
    bank = random_bank(params, n=3)
    obs, _ = jax.jit(jax.vmap(lambda k: reset(k, params, bank)))(jax.random.split(jax.random.PRNGKey(5), 3))
    moves = planar_moves(params)

    @jax.jit
    def windows_and_direct(obs):  # jitted: run eagerly, the 9 ray casts compile op by op
        value = value_channel(obs, params)
        got = move_pose_windows(pose_values(obs, value, params, square_offsets(2)), moves)
        direct = [pose_values(obs, value, params, jnp.asarray(move) + square_offsets(1)) for move in moves]
        return got, jnp.stack(direct, axis=1)

    got, direct = windows_and_direct(obs)
    assert got.shape == (3, 8, 9)
    np.testing.assert_allclose(got, direct, rtol=1e-6, atol=1e-7)
    assert np.ptp(np.asarray(got)) > 0  # the poses differ: the test compares something


def test_value_fields_closed_form():
    """`value_fields` on views whose coarse value channel is constant (means = the constant, no direction) and
    a single cell of value 10.5 cells east of the agent (the means are its weight exp(-d/s) / sum of the weights,
    the move east rises towards it, the move west falls away from it)."""
    from agents.views import planar_moves, value_fields
    from mapping_jax.types import EnvParams

    moves, scales, size = planar_moves(EnvParams.large()), (2.0, 8.0), 32
    view = np.zeros((2, size, size, 10), np.float32)
    view[0, :, :, 8] = 0.3
    view[1, size // 2 + 5, size // 2, 8] = 1.0  # coarse cell centred (10.5, 0.5) cells from the agent
    got = np.asarray(jax.jit(value_fields, static_argnums=(1, 2))(jnp.asarray(view), tuple(map(tuple, moves)),
                                                                   scales))
    assert got.shape == (2, 8, 4)
    np.testing.assert_allclose(got[0, :, :2], 0.3, rtol=1e-5)
    np.testing.assert_allclose(got[0, :, 2:], 0.0, atol=1e-5)
    for a, (dx, dy) in enumerate(moves):
        for k, s in enumerate(scales):
            weight = lambda i, j: np.exp(-np.hypot(2 * i - size + 0.5 - dx, 2 * j - size + 0.5 - dy) / s)
            total = sum(weight(i, j) for i in range(size) for j in range(size))
            np.testing.assert_allclose(got[1, a, k], weight(size // 2 + 5, size // 2) / total, rtol=1e-4)
    east, west = [int(np.flatnonzero((moves == m).all(axis=1))[0]) for m in ((1, 0), (-1, 0))]
    assert np.all(got[1, east, 2:] > 0) and np.all(got[1, west, 2:] < 0)
