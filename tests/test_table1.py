"""experiments.table1: the paper's rows as commands on a budget, and the table it reads back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.checkpoint import save_checkpoint
from agents.overrides import apply_overrides
from agents.presets import get_config
from experiments import table1


def sets_of(command: list[str]) -> list[str]:
    return [command[i + 1] for i, arg in enumerate(command) if arg == "--set"]


def test_every_paper_row_has_the_papers_numbers_and_a_valid_command_on_the_budget(tmp_path):
    learned = [row for row in table1.ROWS if row.preset is not None]
    assert {(r.map, r.name) for r in table1.ROWS} == set(table1.PAPER) | {("large", "ours: cpu_deep_short")}
    for row in learned:
        command = table1.train_command(tmp_path, row, 1, env_steps=400_000)
        config = apply_overrides(get_config(command[command.index("--config") + 1]), sets_of(command))
        assert config.seed == 1 and config.env.preset == row.map
        if (row.map, row.name) in table1.PAPER:  # the paper's 10M / 5M / 50k schedule scaled to 400k
            never_off = get_config(row.preset).exploration.off_step is None  # the paper's DDDQN explores on
            assert config.schedule.total_env_steps == 400_000
            assert config.exploration.off_step == (None if never_off else 200_000), row
            assert config.exploration.decay_steps == 200_000 and config.schedule.learning_starts == 2_000
            assert config.optimiser == get_config(row.preset).optimiser  # the paper's hyper-parameters
        else:  # ours: the preset's own schedule
            assert config.schedule == get_config(row.preset).schedule
    paths = {table1.run_dir(tmp_path, row, 0) for row in learned}
    assert len(paths) == len(learned)  # one directory per row
    assert table1.run_dir(tmp_path, learned[0], 0) == tmp_path / "small" / "dddqn_l_10_h_100_s0"


def test_a_started_run_resumes(tmp_path):
    row = table1.ROWS[1]
    path = table1.run_dir(tmp_path, row, 0)
    path.mkdir(parents=True)
    (path / "config.json").write_text("{}")
    save_checkpoint(path / "checkpoints", {"x": np.zeros(2)}, {"iteration": 1}, tag=1)
    command = table1.train_command(tmp_path, row, 0, env_steps=10_000)
    assert "--resume" in command and "--config" not in command


def test_report_puts_ours_beside_the_paper(tmp_path):
    row = next(r for r in table1.ROWS if r.name == "Deep Rainbow l=1 h=100")
    for seed, end in [(0, 40.0), (1, 50.0)]:
        path = table1.run_dir(tmp_path, row, seed)
        path.mkdir(parents=True)
        (path / "final_eval.json").write_text("{}")
        curve = [end * t / 400 for t in range(401)]
        (path / "study_eval.json").write_text(json.dumps(dict(env_steps=1000, updates=10, minutes=1.0, curve=curve)))
    (tmp_path / "lawnmower.json").write_text(json.dumps({"large": dict(after_50=3.25, end=52.5)}))
    lm = next(r for r in table1.ROWS if r.map == "large" and r.preset is None)
    text = table1.report(tmp_path, [lm, row, table1.ROWS[-1]], [0, 1])
    assert "| large | LM | – | – | 3.2 | 52.5 | 4.5 | 52.7 |" in text
    assert "| large | Deep Rainbow l=1 h=100 | 2 | 1000 | 5.6 ± 0.6 | 45.0 ± 5.0 | 19.3 | 46.3 |" in text
    assert "cpu_deep_short" not in text  # no finished run: no row
    assert (tmp_path / "table1.md").read_text() == text


def test_unknown_rows_and_bad_budgets_are_clear_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        table1.main(["--out", str(tmp_path), "--rows", "large/LM", "large/DQN"])
    assert "unknown row(s) 'large/DQN'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        table1.main(["--out", str(tmp_path), "--env-steps", "10"])
    assert "--env-steps must be >= 1000" in capsys.readouterr().err
