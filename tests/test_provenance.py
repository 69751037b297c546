"""agents.provenance: what a result was computed with, and what changed since."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import pytest

from agents.provenance import PACKAGES, differences, environment


def test_environment_names_the_code_packages_and_devices_as_json():
    record = json.loads(json.dumps(environment()))
    assert set(record["packages"]) == set(PACKAGES) and record["packages"]["jax"] == jax.__version__
    assert record["backend"] == jax.default_backend() and record["device_count"] == jax.device_count()
    assert record["code"] is None or re.fullmatch(r"[0-9a-f]{4,40}(\+changes)?", record["code"]), record["code"]
    assert isinstance(record["cpu"], str) and record["cpu"]


def test_differences_list_each_changed_field_and_nothing_else():
    before = dict(code="abc1234", packages=dict(jax="0.1", numpy="2.0"), cpu="A", xla_flags="", device_count=1)
    assert differences(before, before) == []
    after = dict(before, packages=dict(jax="0.2", numpy="2.0", flax="0.9"), cpu="B")
    assert differences(before, after) == ["flax None -> 0.9", "jax 0.1 -> 0.2", "cpu 'A' -> 'B'"]


def test_constraints_pin_every_declared_dependency_and_name_no_paths():
    """constraints.txt (the README's exact re-run) pins each package pyproject.toml asks for, in every extra."""
    tomllib = pytest.importorskip("tomllib")
    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    declared = project["dependencies"] + [d for extra in project["optional-dependencies"].values() for d in extra]
    canonical = lambda name: re.sub(r"[-_.]+", "-", name).lower()
    wanted = {canonical(re.match(r"[A-Za-z0-9_.-]+", d).group()) for d in declared} | set(PACKAGES)
    lines = [line for line in (root / "constraints.txt").read_text().splitlines() if line and not line.startswith("#")]
    unpinned = [line for line in lines if not re.fullmatch(r"[A-Za-z0-9_.-]+==[A-Za-z0-9_.+-]+", line)]
    assert unpinned == []  # each line NAME==VERSION: no URLs, no paths
    pinned = {canonical(line.split("==")[0]) for line in lines}
    assert wanted - pinned == set()
