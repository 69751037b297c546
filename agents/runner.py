"""Many training runs from one command: each run's `experiments.train` command (new or resumed), run a few at a time.

    commands = {run_dir(out, "cpu", s): run_command(run_dir(out, "cpu", s), "cpu", [f"seed={s}"]) for s in (0, 1)}
    exit_if_failed(train_all(commands, jobs=2))

Used by the study, Table 1 and the coverage runner (`experiments/`): finished
runs are skipped, interrupted ones resume bit for bit, a failed one is
reported and the others go on.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from mapping_jax.cli import exit_with_error


def run_dir(out: Path, name: str, seed: int) -> Path:
    return out / f"{name}_s{seed}"


def run_command(path: Path, preset: str, sets) -> list[str]:
    """The `experiments.train` command of the run in `path`: resumed if it has a checkpoint, else new from
    `preset` with the overrides `sets`.

    A run that stopped before its first checkpoint (no checkpoint, no saved
    policy) has nothing to resume: its folder is moved aside
    (`<run>.no_checkpoint`, then `.no_checkpoint-2`, ...) and the run starts
    over. Finished records without checkpoints (copied from results/) stay.
    """
    from agents.checkpoint import checkpoints_newest_first
    from agents.runs import CHECKPOINT_DIR, CONFIG_FILE, POLICY_DIR

    command = [sys.executable, "-m", "experiments.train", "--out", str(path), "--no-progress"]
    if (path / CONFIG_FILE).exists():
        if checkpoints_newest_first(path / CHECKPOINT_DIR) or (path / POLICY_DIR).exists():
            return command + ["--resume"]
        aside, n = path.with_name(f"{path.name}.no_checkpoint"), 1
        while aside.exists():
            n += 1
            aside = path.with_name(f"{path.name}.no_checkpoint-{n}")
        path.rename(aside)
    return command + ["--config", preset] + [arg for s in sets for arg in ("--set", s)]


def finished(path: Path) -> bool:
    from agents.runs import FINAL_EVAL_FILE  # here: agents.runs brings JAX and the learner

    return (path / FINAL_EVAL_FILE).exists()


def train_all(commands: dict[Path, list[str]], jobs: int, is_finished=finished, poll_seconds: float = 5.0) -> list[Path]:
    """Run every unfinished run's command ({run directory: command}), `jobs` at a time; logs in `<run>.log`.

    is_finished(run directory) -> bool: by default the run has its final
    evaluation. A run whose command fails is reported on stderr when it ends
    (with its log's last line) and the others go on; returns the failed runs.
    """
    pending = [(path, command) for path, command in commands.items() if not is_finished(path)]
    running: list[tuple[Path, subprocess.Popen]] = []
    failed: list[Path] = []
    while pending or running:
        ended = [(path, p) for path, p in running if p.poll() is not None]  # one poll: none ends unseen
        running = [item for item in running if item not in ended]
        for path, process in ended:
            if process.returncode:
                lines = path.with_suffix(".log").read_text().splitlines() or [""]
                print(f"error: {path}: training exited with status {process.returncode}: {lines[-1]}",
                      file=sys.stderr, flush=True)
                failed.append(path)
        while pending and len(running) < jobs:
            path, command = pending.pop(0)
            print(" ".join(command[1:]), flush=True)
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path.with_suffix(".log"), "a") as log:  # the child keeps its copy
                running.append((path, subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)))
        if pending or running:
            time.sleep(poll_seconds)
    return failed


def exit_if_failed(failed: list[Path]) -> None:
    """After the report: exit with an error naming the runs `train_all` saw fail, if any."""
    if failed:
        exit_with_error(f"{len(failed)} run(s) failed, see their logs: " + ", ".join(str(p.with_suffix(".log"))
                                                                                   for p in failed))
