"""The suite's own speed: conftest's compile flags and `experiments.bench_tests`' tables."""

from __future__ import annotations

import os

from conftest import fast_compile_flags
from experiments import bench_tests


def test_compile_flags_keep_a_flag_already_set_and_leave_out_what_xla_rejects(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=3")
    fast_compile_flags(("--xla_backend_optimization_level=1",))  # already chosen: kept, nothing tried
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=3"
    # XLA would abort on the unknown flag: the probe of both fails, each alone is tried, only the known one added
    fast_compile_flags(("--xla_dump_hlo_as_text=false", "--xla_no_such_flag_in_xla=1"))
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=3 --xla_dump_hlo_as_text=false"


def test_summary_sums_tests_and_their_compiles_per_file():
    lines = ["tests/a.py::x\tjit(f)\t2.0", "tests/a.py::x\tjit(g)\t0.5", "tests/a.py::x\tTEST\t4.0",
             "tests/a.py::x\tTRACE\t0.25", "tests/a.py::x\tTRACE\t0.5",  # tracing and lowering: summed apart
             "tests/a.py::x\tTEST\t4.0",  # the xdist controller's copy of the worker's line
             "tests/a.py::y\tTEST\t1.0", "tests/b.py::z\tjit(h)\t1.0", "tests/b.py::z\tTEST\t3.0",
             "(collection)\tjit(k)\t0.25"]
    text = bench_tests.summarize(lines, top=2)
    assert text.startswith("3 tests: 8 s summed, of it compiling 4 s, tracing and lowering 1 s")
    assert "| tests/a.py | 2 | 5.0 | 2.5 | 0.8 |" in text and "| tests/b.py | 1 | 3.0 | 1.0 | 0.0 |" in text
    assert text.index("| tests/a.py |") < text.index("| tests/b.py |")  # slowest file first
    assert "| tests/a.py::x | 4.0 | 2.5 | 0.8 |" in text and "| tests/b.py::z | 3.0 | 1.0 | 0.0 |" in text
    assert "tests/a.py::y |" not in text  # only the top 2 tests
    assert "| jit(f) | 1 | 2.0 |" in text and "| jit(h) | 1 | 1.0 |" in text and "jit(g)" not in text
    assert "| TRACE |" not in text  # not a compiled function
