"""Where the test suite's time goes: each test's time and the XLA compiling, tracing and lowering inside it, per file.

    python -m experiments.bench_tests                       # the default suite, a cold compile cache
    python -m experiments.bench_tests -- tests/test_env.py  # pytest arguments after --

Runs pytest in a subprocess with this module as a plugin (`-p
experiments.bench_tests`): it turns on `jax_log_compiles` and writes one
tab-separated line per finished XLA compilation (test, function, seconds),
per tracing or lowering to MLIR (test, TRACE, seconds) and per test call
(test, TEST, seconds) to a file per process in a fresh
folder, so that xdist workers do not interleave. The compile cache is a
fresh folder too (`-o cache_dir`), so every program is compiled as on a
clean clone. Then it prints the totals, a table per file and the slowest
tests. Times are summed over tests (the wall time is about that over the
number of workers); compare runs only under the same load. The last table
sums the compiles per function name over all tests: a name compiled many
times is a program that tests rebuild (or that misses the compile cache).
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LOG_DIR = "MAPPING_JAX_BENCH_TESTS_DIR"  # set for the pytest subprocess: where its processes write
TRACE = "TRACE"  # the function column of a tracing or lowering line

# ---- the plugin (active only inside that subprocess) ---------------------------------------------------
_current = ["(collection)"]  # the test running now


def _write(name: str, what: str, seconds: str | float) -> None:
    with open(Path(os.environ[LOG_DIR]) / f"{os.getpid()}.tsv", "a") as out:
        out.write(f"{name}\t{what}\t{seconds}\n")


class _Compiles(logging.Handler):
    """Each finished XLA compilation (its function) and each tracing or lowering to MLIR (TRACE)."""

    def emit(self, record):
        message = record.getMessage()
        found = re.match(r"Finished XLA compilation of (.*) in ([0-9.]+) sec", message)
        if found:
            _write(_current[0], found.group(1), found.group(2))
        found = re.match(r"Finished (?:tracing|jaxpr to MLIR module conversion) .* in ([0-9.]+) sec", message)
        if found:
            _write(_current[0], TRACE, found.group(1))


def pytest_configure(config):
    import jax

    jax.config.update("jax_log_compiles", True)
    logger = logging.getLogger("jax._src.dispatch")
    logger.addHandler(_Compiles(logging.WARNING))
    logger.propagate = False  # the compile log would otherwise fill pytest's output


def pytest_runtest_setup(item):
    _current[0] = item.nodeid


def pytest_runtest_logreport(report):  # under xdist the controller logs each test again: summarize keeps one
    if report.when == "call":
        _write(report.nodeid, "TEST", report.duration)


# ---- the report ----------------------------------------------------------------------------------------
def summarize(lines: list[str], top: int = 20) -> str:
    """The tables for the logged `lines` ("test<TAB>function, TEST or TRACE<TAB>seconds")."""
    test, compiled, traced = {}, collections.defaultdict(float), collections.defaultdict(float)
    functions = collections.defaultdict(lambda: [0, 0.0])  # function -> [compiles, seconds], over all tests
    for line in lines:
        name, what, seconds = line.rstrip("\n").split("\t")
        if what == "TEST":
            test[name] = float(seconds)
        elif what == TRACE:
            traced[name] += float(seconds)
        else:
            compiled[name] += float(seconds)
            functions[what][0] += 1
            functions[what][1] += float(seconds)
    per_file = collections.defaultdict(lambda: [0, 0.0, 0.0, 0.0])
    for name, seconds in test.items():
        row = per_file[name.split("::")[0]]
        row[:] = row[0] + 1, row[1] + seconds, row[2] + compiled.get(name, 0.0), row[3] + traced.get(name, 0.0)
    out = [f"{len(test)} tests: {sum(test.values()):.0f} s summed, of it compiling {sum(compiled.values()):.0f} s, "
           f"tracing and lowering {sum(traced.values()):.0f} s",
           "", "| file | tests | s | compiling s | tracing + lowering s |", "|---|---|---|---|---|"]
    out += [f"| {f} | {n} | {t:.1f} | {c:.1f} | {r:.1f} |"
            for f, (n, t, c, r) in sorted(per_file.items(), key=lambda x: -x[1][1])]
    out += ["", "| test | s | compiling s | tracing + lowering s |", "|---|---|---|---|"]
    out += [f"| {name} | {t:.1f} | {compiled.get(name, 0.0):.1f} | {traced.get(name, 0.0):.1f} |"
            for name, t in sorted(test.items(), key=lambda x: -x[1])[:top]]
    out += ["", "| compiled function | compiles | s |", "|---|---|---|"]
    out += [f"| {name} | {n} | {t:.1f} |" for name, (n, t) in sorted(functions.items(), key=lambda x: -x[1][1])[:top]]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_tests", description=__doc__.split("\n\n")[0])
    parser.add_argument("--top", type=int, default=20, help="slowest tests (and compiled functions) listed")
    parser.add_argument("pytest_args", nargs="*", help="passed to pytest (after --)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        logs, cache = Path(folder) / "logs", Path(folder) / "cache"
        logs.mkdir()
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "experiments.bench_tests",
                               "-o", f"cache_dir={cache}", *args.pytest_args], env={**os.environ, LOG_DIR: str(logs)})
        wall = time.perf_counter() - start
        lines = [line for path in sorted(logs.glob("*.tsv")) for line in path.read_text().splitlines()]
    print(f"\npytest exit status {done.returncode}, wall {wall:.0f} s")
    print(summarize(lines, args.top), end="")


if __name__ == "__main__":
    main()
