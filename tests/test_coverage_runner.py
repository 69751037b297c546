"""Figures 7-8: the coverage gridworld's evaluation (agents.evaluation.coverage_entropy_left) and its runner."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from agents.evaluation import coverage_entropy_left
from conftest import coverage_run
from experiments import coverage
from mapping_jax import gridworld as gw


def always_right(obs):
    return jnp.array([0.0, 0.0, 0.0, 1.0])  # up, down, left, right: right whenever it is legal


def test_entropy_left_follows_the_policy_and_vmap_equals_one_layout_at_a_time():
    layouts = gw.layout_bank(("open", "tunnel"))
    left = coverage_entropy_left(always_right, layouts, steps=15, episodes=3, seed=1)
    assert left.shape == (2, 3, 12, 12)
    assert np.all(left <= 1.0) and np.all(left >= 0.0)
    np.testing.assert_array_equal(left[1][:, layouts[1]], 0.0)  # obstacles hold no entropy
    visited = (left < 1.0) & ~layouts[:, None]
    assert np.all(visited.sum(axis=(2, 3)) <= 16)  # the start and at most one new cell per move
    # On the open layout "right" runs along the start's row to the border, then along the border.
    for e in range(3):
        rows, columns = np.nonzero(visited[0, e])
        start_row = rows[np.argmin(columns)]
        assert np.all((rows == start_row) | (columns == 11)) and (columns == 11).any(), (rows, columns)
    alone = coverage_entropy_left(always_right, layouts[1:], steps=15, episodes=3, seed=1)
    np.testing.assert_array_equal(alone[0], left[1])  # the same starts, whatever the other layouts
    np.testing.assert_array_equal(coverage_entropy_left(always_right, layouts, 15, 3, seed=1), left)


def test_runner_commands_report_and_figure(tmp_path):
    command = coverage.train_command(tmp_path, "terminal", 3, ("total_env_steps=2000",))
    assert command[command.index("--config") + 1] == "coverage"
    assert "collision_free=false" in command and "seed=3" in command and "total_env_steps=2000" in command
    for variant in coverage.VARIANTS:
        coverage_run(coverage.run_dir(tmp_path, variant, 0), variant, 0)
    coverage_run(coverage.run_dir(tmp_path, "terminal", 1), "terminal", 1, finished=False)
    assert "--resume" in coverage.train_command(tmp_path, "terminal", 1)
    assert not coverage.finished(coverage.run_dir(tmp_path, "terminal", 1))
    text = coverage.main(["--out", str(tmp_path), "--seeds", "0", "1", "--report"])
    header, _, *rows = [line for line in text.splitlines() if line.startswith("|")]
    assert header.split("|")[3:-1] == [f" {name} " for name in gw.LAYOUTS]
    *learned, reference = rows
    assert [row.split("|")[1:3] for row in learned] == [[" collision_free ", " 1 "], [" terminal ", " 1 "]]
    percent = [float(cell.split("±")[0]) for row in learned for cell in row.split("|")[3:-1]]
    assert all(0.0 <= p < 100.0 for p in percent)  # every start cell is visited
    assert reference.split("|")[1] == " (reference) neighbour-entropy greedy "
    assert all(float(cell) < 65.0 for cell in reference.split("|")[3:-1])  # it covers (3-60 % left, measured)
    assert (tmp_path / "coverage.md").read_text() == text and (tmp_path / "coverage.png").stat().st_size > 5000


def test_neighbour_entropy_reference_reads_the_four_neighbours():
    obs = np.zeros((3, 4, 3), np.float32)
    obs[..., 1] = np.arange(12).reshape(3, 4) / 12.0  # entropy left
    obs[0, 1, 2] = 1.0  # the agent at row 0, column 1
    q = np.asarray(coverage.neighbour_entropy(jnp.asarray(obs)))
    np.testing.assert_allclose(q, [-1.0, 5 / 12, 0.0, 2 / 12])  # up (off the grid), down, left, right
