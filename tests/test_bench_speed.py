"""experiments.bench_speed (the paper's Figure 5): one measured point, the sweep's table, files and figure, its flag errors."""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import math

import pytest

from experiments import bench_speed as bs


def fake_jax(params, maps, batch, steps, with_obs, mesh):
    """A stand-in for bench_env.bench_jax: a speed that depends on the map size, beams and batch."""
    return 1e6 * batch ** 0.5 / (params.grid_shape[0] * params.n_beams)


def fake_numpy(params, maps, steps):
    return 1e4 / (params.grid_shape[0] * params.n_beams)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """One quick sweep for the whole module, with the timed rollouts replaced by `fake_jax` / `fake_numpy`
    (the real ones are measured in `test_one_point_is_measured`): (rows returned, printed text, output folder)."""
    out = tmp_path_factory.mktemp("speed") / "out"
    printed = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(printed):
        patch.setattr(bs, "bench_jax", fake_jax)
        patch.setattr(bs, "bench_numpy", fake_numpy)
        rows = bs.main(["--quick", "--sizes", "8", "12", "--rays", "1", "3", "--out", str(out)])
    return rows, printed.getvalue(), out


def test_one_point_is_measured():
    """bench_env's real rollouts at one (size, beams): positive, finite speeds and their ratios."""
    row = bs.measure(8, 1, batch=4, steps=5, numpy_steps=3, mesh=bs.env_mesh(None))
    assert (row["size"], row["beams"], row["rays"]) == (8, 1, 3)
    for key in ("jax_batch1", "jax_batchB", "numpy"):
        assert math.isfinite(row[key]) and row[key] > 0, (key, row)
    assert row["ratio_batchB"] == pytest.approx(row["jax_batchB"] / row["numpy"])


def printed_rows(text: str) -> list[list[str]]:
    """The table's data lines (between the dashed rule and the summary line), split into cells."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if set(line) == {"-"}) + 1
    return [line.split() for line in itertools.takewhile(lambda line: not line.startswith("slowest"), lines[start:])]


def test_sweep_params_pin_the_papers_settings():
    params = bs.sweep_params(48, 9)
    assert params.grid_shape == (48, 48, 24) and params.n_beams == 9 and params.n_rays == 27
    assert (params.samples_per_voxel, params.sensor_range) == (3, 11)
    assert bs.sweep_params(32, 15).litter_count == 63  # the large preset's density
    maps = bs.random_maps(params)
    lo, hi = params.height_range
    assert maps.heights.shape == (8, 48, 48) and lo <= int(maps.heights.min()) and int(maps.heights.max()) <= hi


def test_quick_sweep_one_row_per_size_and_rays(quick):
    rows, text, _ = quick
    expected = list(itertools.product([8, 12], [1, 3]))
    assert [(row["size"], row["beams"]) for row in rows] == expected
    assert [(int(cells[0]), int(cells[1])) for cells in printed_rows(text)] == expected
    for row in rows:
        assert row["rays"] == 3 * row["beams"]  # 3 rays per beam in the large preset
        for key in ("jax_batch1", "jax_batchB", "numpy"):
            assert math.isfinite(row[key]) and row[key] > 0, (key, row)
        assert row["ratio_batch1"] == pytest.approx(row["jax_batch1"] / row["numpy"])
        assert row["ratio_batchB"] == pytest.approx(row["jax_batchB"] / row["numpy"])
        params = bs.sweep_params(row["size"], row["beams"])
        assert row["jax_batchB"] == fake_jax(params, None, bs.QUICK["batch"], None, True, None)
    assert f"jax b{bs.QUICK['batch']}/s" in text


def test_files_hold_the_printed_numbers(quick):
    rows, text, out = quick
    saved = json.loads((out / "speed.json").read_text())
    assert saved["rows"] == rows
    assert saved["settings"]["batch"] == bs.QUICK["batch"]
    assert (saved["settings"]["samples_per_voxel"], saved["settings"]["sensor_range"]) == (3, 11)
    decimals = [None, None, None, 0, 0, 1, 1, 1]  # as printed: ints, then speeds and ratios rounded
    for cells, row in zip(printed_rows(text), saved["rows"], strict=True):
        for cell, key, places in zip(cells, bs.COLUMNS, decimals, strict=True):
            value = float(cell.replace(",", ""))
            assert value == (row[key] if places is None else pytest.approx(row[key], abs=0.5 * 10**-places + 1e-9)), key
    with open(out / "speed.csv") as f:
        table = list(csv.DictReader(f))
    assert [{key: float(value) for key, value in line.items()} for line in table] == rows
    png = (out / "figure5.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--rays", "3", "4"], "--rays must be odd beam counts >= 1 (EnvParams.n_beams), got 4"),
        (["--rays", "-1"], "--rays must be odd beam counts >= 1 (EnvParams.n_beams), got -1"),
        (["--sizes", "1", "16", "300"], "--sizes must be map sizes in 2..256, got 1 300"),
        (["--batch", "0"], "--batch must be >= 1, got 0"),
        (["--steps", "-5"], "--steps must be >= 1, got -5"),
        (["--numpy-steps", "0"], "--numpy-steps must be >= 1, got 0"),
        (["--devices", "0"], "--devices must be in 1.."),
    ],
)
def test_bad_flags_exit_with_one_error_line(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        bs.main(["--quick", "--out", str(out), *argv])
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert err[len("error: "):].startswith(message), err
    assert not out.exists()


def test_out_that_is_a_file_is_an_error(tmp_path, capsys):
    path = tmp_path / "speed.txt"
    path.write_text("not a folder")
    with pytest.raises(SystemExit):
        bs.main(["--quick", "--out", str(path)])
    assert capsys.readouterr().err == f"error: --out {path}: exists and is not a folder\n"
