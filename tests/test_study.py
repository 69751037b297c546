"""experiments.study: the commands it runs and the validation table it reads back."""

from __future__ import annotations

import json

from agents.overrides import apply_overrides
from agents.presets import get_config
from experiments import study


def test_train_command_starts_then_resumes_each_run(tmp_path):
    new = study.train_command(tmp_path, "ego_stagger", 1)
    sets = [new[i + 1] for i, arg in enumerate(new) if arg == "--set"]
    assert new[new.index("--config") + 1] == "cpu" and "--resume" not in new
    assert "seed=1" in sets and "view=egocentric" in sets and "stagger_starts=true" in sets
    config = apply_overrides(get_config("cpu"), sets)  # every override is a valid config field
    assert config.network.view == "egocentric" and config.schedule.total_env_steps == 600_000
    (tmp_path / "ego_stagger_s1").mkdir()
    (tmp_path / "ego_stagger_s1" / "config.json").write_text(config.to_json())
    resumed = study.train_command(tmp_path, "ego_stagger", 1)
    assert "--resume" in resumed and "--config" not in resumed


def test_validation_table_lines_runs_up_by_env_steps(tmp_path):
    def record(steps, early, end):
        return json.dumps(dict(env_steps=steps, after_50=dict(mean=early), end=dict(mean=end)))

    for name, rows in {"global_s0": [(100, 1.0, 2.0), (200, 3.0, 4.0)], "egocentric_s0": [(200, 5.5, 6.25)]}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "eval.jsonl").write_text("\n".join(record(*r) for r in rows) + "\n")
    table = study.validation_table(tmp_path, ["global", "egocentric"], [0])
    assert "| global_s0 | 1.0 / 2.0 | 3.0 / 4.0 |" in table
    assert "| egocentric_s0 | – | 5.5 / 6.2 |" in table
    assert study.validation_table(tmp_path, ["ego_stagger"], [0]) == ""
