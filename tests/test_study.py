"""experiments.study: the commands it runs and the validation table it reads back."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
from typing import NamedTuple

import numpy as np
import pytest

from agents import reports
from agents.checkpoint import save_checkpoint
from agents.overrides import apply_overrides
from agents.presets import get_config
from agents.provenance import environment
from experiments import study


def test_train_command_starts_then_resumes_each_run(tmp_path):
    new = study.train_command(tmp_path, "ego_stagger", 1)
    sets = [new[i + 1] for i, arg in enumerate(new) if arg == "--set"]
    assert new[new.index("--config") + 1] == "cpu" and "--resume" not in new
    assert "seed=1" in sets and "view=egocentric" in sets and "stagger_starts=true" in sets
    config = apply_overrides(get_config("cpu"), sets)  # every override is a valid config field
    assert config.network.view == "egocentric" and config.schedule.total_env_steps == 600_000
    run = tmp_path / "ego_stagger_s1"
    run.mkdir()
    (run / "config.json").write_text(config.to_json())
    (run / "metrics.jsonl").write_text("{}\n")
    again = study.train_command(tmp_path, "ego_stagger", 1)  # stopped before its first checkpoint: start over
    assert again == new and not run.exists()
    assert (tmp_path / "ego_stagger_s1.no_checkpoint" / "metrics.jsonl").read_text() == "{}\n"  # kept aside
    run.mkdir()
    (run / "config.json").write_text(config.to_json())
    assert study.train_command(tmp_path, "ego_stagger", 1) == new
    assert (tmp_path / "ego_stagger_s1.no_checkpoint-2" / "config.json").exists()
    run.mkdir()
    (run / "config.json").write_text(config.to_json())
    save_checkpoint(run / "checkpoints", {"x": np.zeros(2)}, {"iteration": 1}, tag=1)
    resumed = study.train_command(tmp_path, "ego_stagger", 1)
    assert "--resume" in resumed and "--config" not in resumed and run.exists()
    shutil.rmtree(run / "checkpoints")  # a finished run's records copied without its checkpoints: left alone
    save_checkpoint(run / "policy", {"x": np.zeros(2)}, {"iteration": 1}, tag=1)
    assert study.train_command(tmp_path, "ego_stagger", 1) == resumed and run.exists()


def test_train_all_skips_finished_runs_and_reports_failed_ones(tmp_path, capsys):
    python = lambda code: [sys.executable, "-c", code]
    done, good, bad = tmp_path / "done_s0", tmp_path / "good_s0", tmp_path / "bad_s0"
    done.mkdir()
    (done / "final_eval.json").write_text("{}")
    commands = {done: python("raise SystemExit(3)"),  # finished: not run
                good: python(f"open({str(good / 'final_eval.json')!r}, 'w').write('{{}}')"),
                bad: python("print('error: no checkpoint to resume'); raise SystemExit(2)")}
    good.mkdir()
    assert study.train_all(commands, jobs=2, poll_seconds=0.01) == [bad]
    assert study.finished(good) and not study.finished(bad)
    assert f"error: {bad}: training exited with status 2: error: no checkpoint to resume" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        study.exit_if_failed([bad])
    assert stop.value.code == 2 and str(tmp_path / "bad_s0.log") in capsys.readouterr().err
    study.exit_if_failed([])  # nothing failed: returns


def test_a_finalist_is_its_preset_on_its_own_schedule(tmp_path):
    command = study.train_command(tmp_path, "cpu_value", 2)
    assert command[command.index("--config") + 1] == "cpu_value"
    assert [command[i + 1] for i, arg in enumerate(command) if arg == "--set"] == ["seed=2"]
    assert command[command.index("--out") + 1] == str(tmp_path / "cpu_value_s2")


def test_every_variant_is_a_valid_config_that_differs_from_its_preset():
    for name, (preset, sets) in study.VARIANTS.items():
        config = apply_overrides(get_config(preset), [*sets, "seed=3"])  # raises on an unknown field or value
        assert config.seed == 3 and (not sets or config != apply_overrides(get_config(preset), ["seed=3"])), name
    assert study.overrides("value_h100") == "cpu_value preset entropy_divisor=100"
    assert study.overrides("ego_stagger") == "cpu preset study schedule view=egocentric stagger_starts=true"
    config = apply_overrides(get_config("cpu_value"), study.VARIANTS["value_gamma99"].sets)
    assert config.replay.gamma == 0.99 and config.schedule == get_config("cpu_value").schedule
    both = apply_overrides(get_config("cpu_stack"), study.VARIANTS["g90_ne_support"].sets)
    one = apply_overrides(get_config("cpu_stack"), study.VARIANTS["g90_no_entropy"].sets)
    assert both == dataclasses.replace(one, network=dataclasses.replace(one.network, v_min=-2.0, v_max=20.0))
    assert both.env.entropy_divisor == math.inf and both.replay.gamma == 0.9 == get_config("cpu_gamma90").replay.gamma


def test_baselines_keep_the_default_rewards_whatever_the_variant():
    """The planner maximises the reward: with a variant's h = 100 it finds more litter early (28.1 against 24.9 after
    50 steps), which would move the baseline rows. The baselines act under the default rewards."""
    control = get_config("cpu_value")
    variant = apply_overrides(control, study.VARIANTS["value_h100"].sets)
    assert variant.env.entropy_divisor == 100.0
    assert study.baseline_config(variant) == study.baseline_config(control) == control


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


def test_report_means_over_seeds_with_the_baselines_and_a_plot(tmp_path):
    """From cached evaluations: mean +- std over seeds per step, the baselines' rows, the overlay plot."""
    curve = lambda scale: [scale * t / 400 for t in range(401)]
    for seed, scale in [(0, 40.0), (1, 60.0)]:
        path = tmp_path / f"cpu_value_s{seed}"
        path.mkdir()
        (path / "final_eval.json").write_text("{}")
        litter = {str(t): curve(scale)[t] for t in study.STEPS}
        (path / "study_eval.json").write_text(json.dumps(
            dict(env_steps=720_000, updates=1000 + seed, minutes=90.0, litter=litter, curve=curve(scale))))
        mirrored = {str(t): curve(scale + 4.0)[t] for t in study.STEPS}  # the same runs acting mirrored
        (path / "study_eval_mirror.json").write_text(json.dumps(
            dict(env_steps=720_000, updates=1000 + seed, minutes=90.0, litter=mirrored, curve=curve(scale + 4.0))))
    (tmp_path / "baselines.json").write_text(json.dumps(
        {name: dict(litter={str(t): 1.0 for t in study.STEPS}, curve=curve(10.0)) for name in study.BASELINES}))
    mirror_rows = study.report(tmp_path, ["cpu_value"], [0, 1], mirror=True)
    assert "| cpu_value+mirror | cpu_value preset | 2 | 3.4 ± 0.6 |" in mirror_rows and "| cpu_value | " in mirror_rows
    text = study.report(tmp_path, ["cpu_value", "ego_value"], [0, 1])
    assert "+mirror" not in text
    assert "| cpu_value | cpu_value preset | 2 | 3.1 ± 0.6 | 6.2 ± 1.2 | 12.5 ± 2.5 |" in text
    assert "| 720000 | 1000 | 90 |" in text  # mean updates 1000.5 rounds to even
    assert "| (baseline) planner | – | – | 1.0 |" in text and "ego_value" not in text.split("Validation")[0]
    assert (tmp_path / "study.png").stat().st_size > 0 and (tmp_path / "study.md").read_text() == text
    assert "| cpu_value (2 seeds) | ahead at every step 25–400 (by ≥ 2.5) |" in text  # mean 50 t / 400 vs 10 t / 400
    saved = json.loads((tmp_path / "study_curves.json").read_text())
    assert saved["cpu_value (2 seeds)"][1][400] == 60.0 and len(saved["planner"]) == 1


def test_report_adds_ppo_runs_grouped_by_network_and_policy(tmp_path):
    """PPO rows from experiments.train_ppo run directories: mean +- std over runs at each step."""
    for seed, scale in [(0, 20.0), (1, 30.0)]:
        path = tmp_path / f"ppo_s{seed}"
        (path / "eval").mkdir(parents=True)
        (path / "config.json").write_text(json.dumps(dict(network="mlp", seed=seed)))
        (path / "summary.json").write_text(json.dumps(dict(env_steps=4_000_000 + seed, train_seconds=5880.0)))
        agents = {name: dict(curve_mean=[factor * scale * t / 400 for t in range(401)])
                  for name, factor in [("ppo", 1.0), ("ppo greedy", 2.0)]}
        (path / "eval" / "metrics.json").write_text(json.dumps(dict(agents=agents)))
    text = study.report(tmp_path, [], [0], [tmp_path / "ppo_s0", tmp_path / "ppo_s1"])
    assert "| PPO mlp, ppo | (experiments.train_ppo) | 2 | 1.6 ± 0.3 | 3.1 ± 0.6 |" in text
    assert "| PPO mlp, ppo greedy | (experiments.train_ppo) | 2 | 3.1 ± 0.6 |" in text
    assert "| 50.0 ± 10.0 | 4000000 | – | 98 |" in text  # ppo greedy at step 400, mean env steps, minutes
    assert (tmp_path / "study.png").stat().st_size > 0


def test_report_adds_the_agents_of_evaluate_records_as_baselines(tmp_path):
    """--planners: each agent of an experiments.evaluate metrics.json is a baseline named by its overrides, with
    its own column in the ahead/behind table; a later --earlier leaves it out as it leaves out the baselines."""
    curve = lambda scale: [scale * t / 400 for t in range(401)]
    path = tmp_path / "cpu_value_s0"
    path.mkdir()
    (path / "final_eval.json").write_text("{}")
    (path / "study_eval.json").write_text(json.dumps(dict(env_steps=1, updates=1, minutes=1.0, curve=curve(40.0),
                                                          litter={str(t): curve(40.0)[t] for t in study.STEPS},
                                                          per_map=[[round(c) for c in curve(40.0)]] * 2)))
    (tmp_path / "baselines.json").write_text(json.dumps(
        {name: dict(litter={str(t): 1.0 for t in study.STEPS}, curve=curve(10.0)) for name in study.BASELINES}))
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps(dict(config=dict(overrides={"entropy_divisor": float("inf")}), agents={
        "planner:4": dict(curve_mean=curve(80.0)), "greedy": dict(curve_mean=curve(20.0))})))
    (tmp_path / "curves_planner_4.csv").write_text(  # its two episodes' curves (agents.reports.write_curves_csv)
        "step,litter_mean,litter_std,litter_min,litter_max,false_positives_mean,entropy_mean,discovered_mean,"
        "litter_ep0,litter_ep1\n"
        + "".join(f"{t},0,0,0,0,0,0,0,{round(c)},{round(c)}\n" for t, c in enumerate(curve(80.0))))
    text = study.report(tmp_path, ["cpu_value"], [0], planners=[metrics])
    assert "| (baseline) planner:4 (entropy_divisor=inf) | – | – | 5.0 | 10.0 |" in text
    table = text.split("Against the baselines")[1]
    assert "planner:4 (entropy_divisor=inf) |" in table.splitlines()[2]  # a column of its own
    # the same gap on both maps: no spread, so over 2 s.e. wherever behind
    assert ("behind at 25–400 (by ≤ 40.0, at step 400; over 2 s.e. at 25–400) | ahead at every step 25–400 (by ≥ 1.2) |"
            " 376 of 376 |" in table)  # behind some baseline (planner:4) at every step from 25 to 400
    assert set(study.earlier_curves(tmp_path / "study_curves.json")) == {"cpu_value (1 seeds)"}
    with pytest.raises(SystemExit):
        study.main(["--out", str(tmp_path), "--variants", "cpu_value", "--report", "--planners", "nope.json"])


def test_ppo_runs_that_did_not_finish_are_refused_before_anything_runs(tmp_path, capsys):
    with pytest.raises(SystemExit):
        study.main(["--out", str(tmp_path / "study"), "--variants", "cpu_value", "--ppo", str(tmp_path / "nope")])
    assert "--ppo: not a finished experiments.train_ppo run (no summary.json)" in capsys.readouterr().err
    assert not (tmp_path / "study").exists()


def test_comparison_names_the_steps_behind_and_the_largest_gap():
    """A learner curve against a baseline: ties count as behind, spans are inclusive, the worst step is named."""
    baseline = np.arange(401, dtype=float)
    learner = baseline + 1.0
    learner[30:41] = baseline[30:41] - 2.0  # behind at 30..40
    learner[40] = baseline[40] - 3.5  # the worst, at 40
    learner[100] = baseline[100]  # a tie
    assert reports.comparison(learner, baseline) == "behind at 30–40, 100 (by ≤ 3.5, at step 40)"
    assert reports.comparison(baseline + 0.25, baseline) == "ahead at every step 25–400 (by ≥ 0.2)"
    table = reports.baseline_table({"learner": learner[None], "b": baseline[None], "c": baseline[None] - 5.0},
                                   ["b", "c"])
    assert "| learner | behind at 30–40, 100 (by ≤ 3.5, at step 40) | ahead at every step" in table
    assert table.rstrip().splitlines()[-1].endswith("| 12 of 376 |")  # 30..40 and the tie at 100 (c is never ahead)
    learner[:25] = -10.0  # before the first step counted: ignored
    assert reports.comparison(learner, baseline, first=41) == "behind at 100 (by ≤ 0.0, at step 100)"


def test_comparison_says_where_the_gap_is_over_two_standard_errors_of_the_per_map_gap():
    """Four maps: at 30..40 each is 1 behind (s.e. 0: over 2 s.e.); at 100 they split -3 / +2 (mean -0.5, s.e.
    sqrt(25 / 3) / 2 = 1.44: within); elsewhere 1 ahead."""
    baseline = np.arange(401, dtype=float)
    gaps = np.ones((4, 401))
    gaps[:, 30:41] = -1.0
    gaps[:, 100] = [-3.0, 2.0, -3.0, 2.0]
    learner = baseline + gaps.mean(axis=0)
    assert (reports.comparison(learner, baseline, map_gaps=gaps)
            == "behind at 30–40, 100 (by ≤ 1.0, at step 30; over 2 s.e. at 30–40)")
    assert (reports.comparison(learner, baseline, first=41, map_gaps=gaps)
            == "behind at 100 (by ≤ 0.5, at step 100; over 2 s.e. nowhere)")


class FakeResults(NamedTuple):
    """What `study.baselines` returns per agent, as far as the cache reads it (agents.evaluation.Results)."""

    litter_found: np.ndarray  # (episodes, T + 1)

    def row(self, t):
        return dict(mean=float(self.litter_found[:, t].mean()))


def test_baseline_cache_is_topped_up_with_the_baselines_it_lacks(tmp_path, monkeypatch):
    """An OUT/baselines.json from before planner:3 and planner:4 keeps its rows; only the missing ones are evaluated."""
    record = lambda value: dict(litter={str(t): value for t in study.STEPS}, curve=[value] * 401)
    (tmp_path / "baselines.json").write_text(json.dumps({"lawnmower": record(1.0), "greedy": record(2.0)}))
    asked = []

    def fake(config, names):
        asked.extend(names)
        return {name: FakeResults(np.full((3, 401), float(i + 3))) for i, name in enumerate(names)}

    monkeypatch.setattr(study, "baselines", fake)
    monkeypatch.setattr("agents.runs.load_config", lambda run: None)
    records = study.baseline_curves(tmp_path, tmp_path / "run")
    assert asked == ["planner", "planner:3", "planner:4"] and list(records) == list(study.BASELINES)
    assert records["lawnmower"]["litter"]["50"] == 1.0 and records["planner:4"]["curve"][400] == 5.0
    assert json.loads((tmp_path / "baselines.json").read_text()) == records
    assert study.baseline_curves(tmp_path, tmp_path / "run") == records and len(asked) == 3  # now from the cache


def test_a_new_baseline_cache_records_what_made_it_and_warns_when_that_changed(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(study, "baselines", lambda config, names: {n: FakeResults(np.ones((2, 401))) for n in names})
    monkeypatch.setattr("agents.runs.load_config", lambda run: None)
    first = study.baseline_curves(tmp_path, tmp_path / "run", ["greedy"])
    assert json.loads((tmp_path / "baselines.json").read_text())["environment"] == environment()
    assert study.baseline_curves(tmp_path, tmp_path / "run", ["greedy"]) == first
    assert "warning" not in capsys.readouterr().out  # same code, same machine
    monkeypatch.setattr("agents.provenance.environment", lambda: dict(environment(), cpu="another CPU"))
    assert study.baseline_curves(tmp_path, tmp_path / "run", ["greedy"]) == first
    assert "may not be what this code on this machine gives (cpu " in capsys.readouterr().out


def test_a_planners_record_without_overrides_stands_in_for_the_builtin_baselines(tmp_path, monkeypatch):
    """With an experiments.evaluate record of all five baselines (default rewards), the report neither evaluates
    them nor needs OUT/baselines.json, and the record's curves are the ones compared."""
    curve = [t / 10 for t in range(401)]
    path = tmp_path / "cpu_value_s0"
    path.mkdir()
    (path / "final_eval.json").write_text("{}")
    (path / "study_eval.json").write_text(json.dumps(dict(env_steps=1, updates=1, minutes=1.0, curve=curve,
                                                          litter={str(t): curve[t] for t in study.STEPS})))
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps(dict(config=dict(overrides={}), agents={
        name: dict(curve_mean=[2 * c for c in curve]) for name in study.BASELINES})))
    monkeypatch.setattr(study, "baselines", lambda config, names: pytest.fail(f"evaluated {names}"))
    text = study.report(tmp_path, ["cpu_value"], [0], planners=[metrics])
    assert not (tmp_path / "baselines.json").exists()
    assert "| (baseline) planner:4 | – | – | 5.0 | 10.0 |" in text and text.count("(baseline)") == 5


def test_an_earlier_reports_learners_join_the_table_without_their_runs(tmp_path, capsys):
    """--earlier: the learner curves of an old study_curves.json become rows and plot lines; its baselines do not."""
    old = tmp_path / "old_curves.json"
    old.write_text(json.dumps({"value_move (3 seeds)": [[t / 10 for t in range(401)], [t / 5 for t in range(401)]],
                               "planner": [[0.0] * 401]}))
    earlier = study.earlier_curves(old)
    assert list(earlier) == ["value_move (3 seeds)"]
    text = study.report(tmp_path / "new", [], [0], earlier=earlier)
    assert "| value_move (3 seeds) | (earlier report) | 2 | 3.8 ± 1.2 | 7.5 ± 2.5 |" in text
    assert "planner" not in text and (tmp_path / "new" / "study.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        study.main(["--out", str(tmp_path / "x"), "--variants", "cpu_value", "--report", "--earlier", str(tmp_path / "no")])
    assert "--earlier: no such file" in capsys.readouterr().err


def test_overlay_curves_past_the_ten_colours_get_a_new_line_style(tmp_path, monkeypatch):
    """The 11th curve would repeat the 1st one's colour: it is dashed instead; many curves' legend goes outside."""
    from agents import plots

    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)  # keep the figure to read its lines
    curves = {f"agent {i}": np.full((2, 5), float(i)) for i in range(12)}
    plots.plot_litter_overlay(curves, tmp_path / "overlay.png")
    lines = [line for line in figures[0].axes[0].get_lines() if line.get_label().startswith("agent")]
    styles = [(line.get_color(), line.get_linestyle()) for line in lines]
    assert [s for _, s in styles] == ["-"] * 10 + ["--"] * 2
    assert len(set(styles)) == 12  # every curve can be told apart
    # a dozen labels would cover the curves: the legend sits right of the axes (the figure widens for it)
    figure = figures[0]
    figure.canvas.draw()
    legend, axes = figure.axes[0].get_legend().get_window_extent(), figure.axes[0].get_window_extent()
    assert legend.x0 > axes.x1 and figure.get_size_inches()[0] > 10
    plots.plot_litter_overlay(dict(list(curves.items())[:3]), tmp_path / "few.png")
    legend, axes = figures[1].axes[0].get_legend().get_window_extent(), figures[1].axes[0].get_window_extent()
    assert axes.x0 < legend.x0 < legend.x1 < axes.x1  # a few: inside, lower right
