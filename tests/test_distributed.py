"""Several processes (`jax.distributed`, CPU gloo collectives): the train command on 2 processes of 1 CPU device
each trains bit for bit the run of 1 process with 2 devices."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import train

# The small gridworld of the learner tests' size, through the command line.
SMALL = ["--config", "coverage", "--steps", "320", "--no-progress", "--devices", "2",
         "--set", "num_envs=4", "--set", "env_steps_per_update=4", "--set", "iterations_per_chunk=20",
         "--set", "learning_starts=32", "--set", "buffer_size=800", "--set", "batch_size=16",
         "--set", "max_steps=30", "--set", "decay_steps=400", "--set", "checkpoint_every_chunks=2"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def command(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "experiments.train", *SMALL, "--out", str(out), *extra]


def leaf_files(run: Path) -> dict[str, bytes]:
    latest = run / "checkpoints" / (run / "checkpoints" / "LATEST").read_text().strip()
    return {p.name: p.read_bytes() for p in sorted(latest.glob("leaf_*.npy"))}


@pytest.mark.slow  # three processes compile the learner (about 90 s); tests/test_data_parallel.py has the fast checks
def test_two_processes_train_the_run_of_one_process_with_two_devices(tmp_path):
    root = Path(__file__).resolve().parents[1]
    coordinator = f"localhost:{free_port()}"
    workers = [subprocess.Popen(command(tmp_path / "two", "--coordinator", coordinator, "--num-processes", "2",
                                        "--process-id", str(i)), cwd=root, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True) for i in (0, 1)]
    one = subprocess.run(command(tmp_path / "one"), cwd=root, capture_output=True, text=True, timeout=600)
    outputs = [w.communicate(timeout=600)[0] for w in workers]
    assert one.returncode == 0, one.stderr[-3000:]
    for w, output in zip(workers, outputs):
        assert w.returncode == 0, output[-3000:]
    a, b = leaf_files(tmp_path / "one"), leaf_files(tmp_path / "two")
    assert len(a) > 20 and a.keys() == b.keys()
    assert [name for name in a if a[name] != b[name]] == []
    lines = lambda run: (run / "metrics.jsonl").read_text().splitlines()
    assert len(lines(tmp_path / "one")) == len(lines(tmp_path / "two")) == 4  # 320 env steps = 4 chunks of 80


def test_process_settings_go_together(capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--config", "tiny", "--out", "unused", "--num-processes", "2"])
    assert exit_info.value.code == 2
    assert "give all three or none" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--config", "tiny", "--out", "unused", "--coordinator", "localhost:1", "--num-processes", "2",
                    "--process-id", "2"])
    assert "process id must be in 0..1, got 2" in capsys.readouterr().err
