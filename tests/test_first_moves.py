"""experiments.first_moves: the first move of a Q-function beside the planner's, at the centre start."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.first_moves import first_moves, main
from mapping_jax.env import init_state, legal_action_mask, start_position
from mapping_jax.litter import place_litter
from mapping_jax.types import EnvParams
from tests.conftest import coverage_run, random_bank


def test_moves_and_gaps_of_a_known_q_function():
    """Q = the action index: the greedy move is the highest legal one, the gap 1, the spread highest - lowest legal."""
    params = dataclasses.replace(EnvParams.small(), start="centre")
    heights = random_bank(params, n=3, seed=2).heights
    result = first_moves(lambda obs: jnp.arange(params.n_actions, dtype=jnp.float32), params, heights, horizon=1)
    key = jax.random.key(0)

    @jax.jit
    def legal_at_start(h):
        state = init_state(h, place_litter(key, h, params), start_position(key, params), params)
        return legal_action_mask(state, params)

    for i in range(3):
        legal = np.flatnonzero(np.asarray(legal_at_start(heights[i])))
        assert result["learner"][i] == legal.max() and result["planner"][i] in legal
        assert result["gap"][i] == 1.0 and result["spread"][i] == legal.max() - legal.min()


def test_cli_refuses_a_gridworld_run(tmp_path, capsys):
    coverage_run(tmp_path / "run", "collision_free", 0)
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert "trained on the coverage env; first moves need the mapping env" in capsys.readouterr().err
