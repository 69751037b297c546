"""Every notebook in notebooks/ executes without error on a tiny configuration (MAPPING_JAX_QUICK=1).

`paper_figures.ipynb` redraws from run directories: the test makes tiny ones
(`tiny_runs`: an untrained policy, one measured speed point, short metric
files) and points the notebook at them with MAPPING_JAX_RUNS.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import nbformat
import pytest
from nbclient import NotebookClient

from agents.checkpoint import save_checkpoint
from agents.envs import make_env
from agents.networks import make_network
from agents.presets import get_config
from agents.runs import validation_maps
from experiments import bench_speed
from experiments import coverage
from conftest import coverage_run, init_variables

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def tiny_runs(root: Path) -> Path:
    """The folders paper_figures.ipynb reads, made small: Table 1 (the lawn mower cached), Figure 5 (one
    point), the coverage runs, and a mapping run with metric files and an untrained saved policy (of the
    `tiny` preset's small network, which compiles faster than the best preset's)."""
    (root / "table1").mkdir(parents=True)
    (root / "table1" / "lawnmower.json").write_text(json.dumps(
        {"large": dict(after_50=3.25, end=52.4), "small": dict(after_50=8.2, end=56.6)}))
    (root / "speed").mkdir()
    rays = bench_speed.sweep_params(8, 1).n_rays  # a row as bench_speed.measure writes it (tested on its own)
    row = dict(size=8, beams=1, rays=rays, jax_batch1=2000.0, jax_batchB=8000.0, numpy=50.0, ratio_batch1=40.0,
               ratio_batchB=160.0)
    bench_speed.write_tables([row], {"batch": 4}, root / "speed")
    for variant in coverage.VARIANTS:
        coverage_run(coverage.run_dir(root / "coverage", variant, 0), variant, 0)
    run = root / "final" / "cpu_deep_short_s0"  # the notebook's folder name; the tiny preset's network inside
    run.mkdir(parents=True)
    config = get_config("tiny")
    (run / "config.json").write_text(config.to_json())
    (run / "metrics.jsonl").write_text("".join(json.dumps(
        {"env_steps": 8000 * n, "litter_found": 10.0 * n, "loss": 1.0 / n, "chunk_seconds": 30.0}) + "\n"
        for n in (1, 2)))
    (run / "eval.jsonl").write_text(json.dumps(
        {"env_steps": 16000, "after_50": {"mean": 5.0, "std": 1.0}, "end": {"mean": 20.0, "std": 3.0}}) + "\n")
    env = make_env(config.env, validation_maps(config))  # the network's shapes only
    network = make_network(config.network, env.num_actions, config.env.network_env_params())
    save_checkpoint(run / "policy", init_variables(network, env.obs_shape), {"iteration": 1}, tag=1)
    return root


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/ holds no notebook"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch, tmp_path):
    monkeypatch.setenv("MAPPING_JAX_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    runs = tiny_runs(tmp_path / "runs") if path.name == "paper_figures.ipynb" else tmp_path
    monkeypatch.setenv("MAPPING_JAX_RUNS", str(runs))
    if jax.config.jax_compilation_cache_dir:  # the kernel shares the suite's compiled programs (conftest)
        for name in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                     "jax_persistent_cache_min_entry_size_bytes"):
            monkeypatch.setenv(name.upper(), str(getattr(jax.config, name)))
    notebook = nbformat.read(path, as_version=4)
    assert all(not cell.get("outputs") for cell in notebook.cells if cell.cell_type == "code"), \
        f"{path.name} is stored with outputs; clear them before committing"
    NotebookClient(notebook, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    if path.name == "paper_figures.ipynb":
        text = "".join(output.get("text", "") for cell in notebook.cells for output in cell.get("outputs", []))
        assert "is not there yet" not in text, text  # every section found its runs
        for name in ("figure5.png", "litter_curves.png", "training_cpu_deep_short_s0.png", "figure20.png", "figure1.png"):
            assert (runs / "figures" / name).stat().st_size > 5000, name
        assert (runs / "coverage" / "coverage.png").exists()
