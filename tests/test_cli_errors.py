"""Ordinary mistakes on the command line: one `error:` line on stderr, exit status 2, no traceback;
and runs whose checkpoints are damaged are never treated as new runs (their history stays)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agents import plots, runs
from agents.checkpoint import save_checkpoint
from agents.evaluation import evaluate
from agents.presets import get_config
from experiments import evaluate as ev
from experiments import train as tr


def _fails(main, argv, capsys) -> str:
    """Run a CLI main that must fail; return its one error line (without the 'error: ' prefix)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err[len("error: "):].strip()


# ---- experiments.evaluate ------------------------------------------------------------------------

EVAL = ["--agent", "random", "--preset", "small", "--no-progress"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--maps", "/nonexistent"], "--maps '/nonexistent': not validation/train/all, nor an existing map file or folder"),
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
        (["--steps", "-5"], "--steps must be >= 1, got -5"),
        (["--chunk", "0"], "--chunk must be >= 1, got 0"),
        (["--episodes", "2", "--episode-view", "99"], "--episode-view must be an episode in 0..1, got 99"),
        (["--set", "nonsense"], "--set: --set expects key=value, got 'nonsense'"),
        (["--set", "nonsense=3"], "--set: unknown EnvParams field 'nonsense'; known: "),
        (["--set", "n_beams=3.5"], "--set: n_beams expects an integer, got '3.5'"),
        (["--set", "fan_deg=720"], "--set: invalid EnvParams: fan_deg must be a number in (0, 180) degrees, got 720"),
    ],
)
def test_evaluate_cli_errors(tmp_path, capsys, extra, message):
    assert _fails(ev.main, EVAL + ["--out", str(tmp_path / "out")] + extra, capsys).startswith(message)
    assert not (tmp_path / "out").exists()


def test_evaluate_cli_agent_that_is_not_a_run(tmp_path, capsys):
    folder = tmp_path / "not_a_run"
    folder.mkdir()
    argv = ["--agent", str(folder), "--preset", "small", "--out", str(tmp_path / "out"), "--no-progress"]
    assert _fails(ev.main, argv, capsys) == f"{folder} is not a training run: no config.json"


def test_evaluate_cli_maps_out_of_range(tmp_path, capsys):
    maps = tmp_path / "maps.npy"
    np.save(maps, np.random.default_rng(0).integers(0, 50, (2, 8, 8)))
    # Heights are rescaled to the height range when loaded: a bank file with raw heights is fine ...
    argv = EVAL + ["--maps", str(maps), "--set", "grid_shape=(8, 8, 24)", "--set", "n_beams=3", "--set", "litter_count=5",
                   "--episodes", "1", "--steps", "2", "--out", str(tmp_path / "out")]
    ev.main(argv)
    # ... but maps handed to the library as they are must lie below the flight altitude.
    from agents.policies import random_policy
    from mapping_jax.maps import MapBank
    from mapping_jax.types import EnvParams
    import jax.numpy as jnp

    bad = MapBank(jnp.full((1, 8, 8), 15, jnp.int32).at[0, 0, 0].set(22))
    params = EnvParams.small(grid_shape=(8, 8, 24), n_beams=3, litter_count=5)
    with pytest.raises(ValueError, match=r"map heights span 15\.\.22 but must lie in 0\.\.13"):
        evaluate(random_policy(), params, bad, episodes=1, steps=2)


# ---- experiments.train ---------------------------------------------------------------------------


def _fake_run(out, checkpoints: int = 2):
    """A run directory as training leaves it: config, 3 metric lines, `checkpoints` checkpoint folders."""
    out.mkdir(parents=True)
    (out / runs.CONFIG_FILE).write_text(get_config("tiny").to_json())
    lines = [json.dumps({"env_steps": 200 * (n + 1), "litter_found": float(n)}) + "\n" for n in range(3)]
    (out / runs.METRICS_FILE).write_text("".join(lines))
    for tag in range(1, checkpoints + 1):
        save_checkpoint(out / runs.CHECKPOINT_DIR, {"x": np.zeros(3)}, {"metrics_lines": tag}, tag=tag)
    return "".join(lines)


def test_train_resume_without_a_run_says_so(tmp_path, capsys):
    out = tmp_path / "empty"
    message = _fails(tr.main, ["--out", str(out), "--resume"], capsys)
    assert message == f"--resume: {out} holds no run to resume (no config.json); start a new one with --config NAME"


def test_train_resume_before_the_first_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    _fake_run(out, checkpoints=0)
    message = _fails(tr.main, ["--out", str(out), "--resume", "--config", "tiny"], capsys)
    assert message.startswith(f"--resume: {out} holds a run but no checkpoint to resume from")


@pytest.mark.parametrize("latest", [b"", b"\x00\xff garbage"])
def test_train_empty_or_corrupt_latest_still_resumes(tmp_path, latest):
    out = tmp_path / "run"
    _fake_run(out)
    (out / runs.CHECKPOINT_DIR / "LATEST").write_bytes(latest)
    args = tr.build_parser().parse_args(["--out", str(out), "--resume", "--config", "tiny"])
    with pytest.warns(UserWarning, match="LATEST is empty or names no complete checkpoint; using the newest folder"):
        config, resuming = tr.resolve_config(args)
    assert resuming and config == get_config("tiny")  # not a new run that would start over


def test_train_every_checkpoint_damaged_leaves_the_run_untouched(tmp_path, capsys):
    out = tmp_path / "run"
    history = _fake_run(out)
    for folder in (out / runs.CHECKPOINT_DIR).glob("ckpt-*"):
        (folder / "manifest.json").write_text('{"leaves": [')  # truncated
    message = _fails(tr.main, ["--out", str(out), "--resume", "--no-progress", "--no-eval"], capsys)
    assert message.startswith(f"no intact checkpoint in {out / runs.CHECKPOINT_DIR}: checkpoint ")
    assert "manifest.json" in message and message.endswith("the run's files were left untouched")
    assert (out / runs.METRICS_FILE).read_text() == history


@pytest.mark.parametrize("minutes", ["-1", "0", "nan"])
def test_train_minutes_must_be_positive(tmp_path, capsys, minutes):
    message = _fails(tr.main, ["--config", "tiny", "--out", str(tmp_path / "r"), "--minutes", minutes], capsys)
    assert message.startswith("--minutes must be a positive number of minutes")


def test_train_usage_names_the_module(capsys):
    tr.build_parser().print_usage()
    assert capsys.readouterr().out.startswith("usage: python -m experiments.train ")


def test_metrics_lines_are_strict_json(tmp_path):
    path = tmp_path / "metrics.jsonl"
    runs._append_json(path, {"env_steps": 1, "litter_found": math.nan, "loss": math.inf, "nested": {"q": math.nan}})
    line = path.read_text()
    assert "NaN" not in line and "Infinity" not in line
    assert json.loads(line) == {"env_steps": 1, "litter_found": None, "loss": None, "nested": {"q": None}}


def test_training_curve_has_no_empty_panel(tmp_path):
    import matplotlib.image

    (tmp_path / runs.METRICS_FILE).write_text(
        "".join(json.dumps({"env_steps": 100 * n, "litter_found": None if n % 2 else float(n), "loss": 1.0 / (n + 1)})
                + "\n" for n in range(8)))
    runs.plot_run(tmp_path, "litter_found")  # no eval.jsonl: two panels, not three
    width_two = matplotlib.image.imread(tmp_path / runs.PLOT_FILE).shape[1]
    (tmp_path / runs.EVAL_FILE).write_text(json.dumps(
        {"env_steps": 400, "end": {"mean": 3.0, "std": 1.0}, "after_50": {"mean": 1.0, "std": 0.5}}) + "\n")
    runs.plot_run(tmp_path, "litter_found")
    width_three = matplotlib.image.imread(tmp_path / runs.PLOT_FILE).shape[1]
    assert width_two * 3 == width_three * 2
    # Timed chunks add validation against training minutes; at_350 (newer runs) is drawn where present.
    (tmp_path / runs.METRICS_FILE).write_text("".join(json.dumps(
        {"env_steps": 100 * n, "litter_found": 1.0, "loss": 1.0, "chunk_seconds": 30.0}) + "\n" for n in range(1, 9)))
    with open(tmp_path / runs.EVAL_FILE, "a") as f:
        f.write(json.dumps({"env_steps": 800, "end": {"mean": 4.0, "std": 1.0}, "after_50": {"mean": 2.0, "std": 0.5},
                            "at_350": {"mean": 3.5, "std": 1.0}}) + "\n")
    runs.plot_run(tmp_path, "litter_found")
    assert matplotlib.image.imread(tmp_path / runs.PLOT_FILE).shape[1] * 3 == width_three * 4
    metrics = [json.loads(line) for line in (tmp_path / runs.METRICS_FILE).read_text().splitlines()]
    np.testing.assert_allclose(plots.training_minutes(metrics, np.array([50, 100, 400, 450, 800])),
                               [0.0, 0.5, 2.0, 2.0, 4.0])
