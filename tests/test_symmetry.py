"""agents.symmetry: the map's mirrors carry the mapping env onto itself; Q averaged over them is mirror-invariant.

(`mirror_transitions`, the replay augmentation, is tested through the learner: tests/test_learner.py.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.symmetry import MIRRORS, MirroredQ, mirror_observation, mirrored_actions
from mapping_jax.dynamics import action_table_numpy
from mapping_jax.env import legal_action_mask, reset
from mapping_jax.observation import observe
from mapping_jax.sensor import cast_rays
from mapping_jax.types import EnvParams
from tests.conftest import random_bank


def mirrored_state(state, params, flip_x: bool, flip_y: bool):
    """The env state mirrored by hand: heights and belief flipped, the agent's cell moved to its mirror image."""
    size_x, size_y, _ = params.grid_shape
    heights, belief, position = state.heights, state.belief, state.position
    if flip_x:
        heights, belief, position = heights[::-1], belief[::-1], position.at[0].set(size_x - 1 - position[0])
    if flip_y:
        heights, belief, position = heights[:, ::-1], belief[:, ::-1], position.at[1].set(size_y - 1 - position[1])
    return state.replace(heights=heights, belief=belief, position=position)


@pytest.fixture(scope="module")
def walked():
    """(params, states): 6 large-preset states at random cells, with random beliefs (as if much had been measured)."""
    params = EnvParams.large(start="random")
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    _, states = jax.vmap(lambda k: reset(k, params, random_bank(params, n=3)))(keys)
    belief = 4.0 * jax.random.normal(jax.random.PRNGKey(4), states.belief.shape)
    return params, states.replace(belief=belief)


@pytest.mark.parametrize("g", range(4))
def test_mirroring_the_observation_equals_observing_the_mirrored_state(walked, g):
    params, states = walked
    direct = jax.vmap(lambda s: observe(mirrored_state(s, params, *MIRRORS[g]), params))(states)
    obs = jax.vmap(lambda s: observe(s, params))(states)
    np.testing.assert_array_equal(np.asarray(mirror_observation(obs, g)), np.asarray(direct))


@pytest.mark.parametrize("g", range(4))
def test_the_mirrored_state_allows_the_mirrored_moves(walked, g):
    params, states = walked
    table = mirrored_actions(params.action_set)
    legal = np.asarray(jax.vmap(lambda s: legal_action_mask(s, params))(states))
    mirrored = np.asarray(jax.vmap(lambda s: legal_action_mask(mirrored_state(s, params, *MIRRORS[g]), params))(states))
    np.testing.assert_array_equal(mirrored[:, table[g]], legal)


def test_the_sonar_measures_the_mirror_image_of_what_it_measures():
    """Same cells (mirrored) with the same accuracies from the mirrored pose over the mirrored seafloor."""
    params = EnvParams.large()
    size_x, size_y, _ = params.grid_shape
    rng = np.random.default_rng(0)
    rays = jax.jit(lambda h, p: cast_rays(h, p, None, params))

    def measured(heights, x, y):
        hits = jax.device_get(rays(jnp.asarray(heights, jnp.int32), jnp.array([x, y, params.altitude])))
        cells = {}
        for ok, (i, j), ratio in zip(hits.measured, hits.cell, hits.log_accuracy_ratio):
            if ok:
                cells[(int(i), int(j))] = cells.get((int(i), int(j)), 0.0) + float(ratio)
        return cells

    for _ in range(12):
        heights = rng.integers(0, 12, (size_x, size_y))
        x, y = (int(v) for v in rng.integers(0, size_x, 2))
        base = measured(heights, x, y)
        assert len(base) > 3
        for flip_x, flip_y in MIRRORS[1:]:
            flipped = heights[::-1] if flip_x else heights
            flipped = flipped[:, ::-1] if flip_y else flipped
            seen = measured(flipped, size_x - 1 - x if flip_x else x, size_y - 1 - y if flip_y else y)
            back = {(size_x - 1 - i if flip_x else i, size_y - 1 - j if flip_y else j): r for (i, j), r in seen.items()}
            assert back.keys() == base.keys()
            np.testing.assert_allclose([back[c] for c in base], list(base.values()), rtol=1e-6)


@pytest.mark.parametrize("action_set", ["planar4", "planar8"])
def test_mirrored_actions_are_the_moves_mirror_images(action_set):
    moves = action_table_numpy(action_set)[0]
    table = mirrored_actions(action_set)
    np.testing.assert_array_equal(table[0], np.arange(len(moves)))
    for g, (flip_x, flip_y) in enumerate(MIRRORS):
        sign = np.array([-1 if flip_x else 1, -1 if flip_y else 1, 1])
        np.testing.assert_array_equal(moves[table[g]], moves * sign)
        np.testing.assert_array_equal(table[g][table[g]], np.arange(len(moves)))  # each mirror is its own inverse
    with pytest.raises(ValueError, match="planar action set"):
        mirrored_actions("full")


def test_mirrored_q_is_mirror_invariant_and_leaves_an_invariant_q_as_it_is(walked):
    params, states = walked
    obs = jax.vmap(lambda s: observe(s, params))(states)
    table = mirrored_actions(params.action_set)
    weights = jax.random.normal(jax.random.PRNGKey(0), (obs[0].size, params.n_actions))
    skewed = lambda w, o: jnp.tanh(o.reshape(o.shape[0], -1) @ w)  # no symmetry at all
    q = MirroredQ(skewed, params.action_set)
    base = np.asarray(q(weights, obs))
    for g in range(len(MIRRORS)):
        mirrored = np.asarray(q(weights, mirror_observation(obs, g)))
        np.testing.assert_allclose(mirrored[:, table[g]], base, rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(skewed(weights, obs)), base, atol=1e-3), "averaging should change a skewed Q"

    def invariant(w, o):  # per move: the belief at the cell it leads to, the same in every mirror
        def one(o):
            x, y = jnp.argwhere(o[..., 3] > -1, size=1)[0]
            return jnp.stack([o[x + dx, y + dy, 1] for dx, dy, _ in action_table_numpy(params.action_set)[0]])

        return jax.vmap(one)(o)

    np.testing.assert_allclose(np.asarray(MirroredQ(invariant, params.action_set)(None, obs[:1])),
                               np.asarray(invariant(None, obs[:1])), rtol=1e-6)
    assert MirroredQ(skewed, params.action_set) == q and hash(MirroredQ(skewed, params.action_set)) == hash(q)
