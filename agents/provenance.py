"""What a result was computed with: the code's commit, the packages, the CPU, the XLA devices and flags.

The same seed gives the same run only on the same software and hardware: XLA
compiles for the host CPU it finds, so another CPU model (another vector
width, FMA or not) or another jaxlib can round a reduction differently, and a
training run's trajectories part from the first gradient update on. Run
directories (`agents.runs`) and evaluation reports (`experiments.evaluate`)
record `environment()`, so a result that does not reproduce says why it may not.

    record = environment()             # {"code": "1a2b3c4", "packages": {...}, "cpu": "...", ...}
    differences(old_record, record)    # ["jaxlib 0.10.1 -> 0.10.2", ...]
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import jax

PACKAGES = ("jax", "jaxlib", "flax", "optax", "chex", "numpy")


def code_version() -> str | None:
    """The project's git commit (short hash, "+changes" if the work tree differs from it), or None outside git."""
    here = Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "--short", "HEAD")
    if commit is None:
        return None
    changed = git("status", "--porcelain", "--untracked-files=no")
    return commit + ("+changes" if changed else "")


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def environment() -> dict[str, Any]:
    """The software and hardware a computation ran on (JSON-ready)."""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    devices = jax.devices()
    return dict(code=code_version(), python=platform.python_version(), packages=versions, cpu=cpu_model(),
                cpu_count=os.cpu_count(), backend=jax.default_backend(), device_kind=devices[0].device_kind,
                device_count=len(devices), xla_flags=os.environ.get("XLA_FLAGS", ""))


def differences(before: dict[str, Any], after: dict[str, Any]) -> list[str]:
    """What differs from `before` to `after`, one "what a -> b" each; any of it can change floating-point
    results (the code's commit too, though most commits do not)."""
    changed = []
    for name in sorted(set(before.get("packages", {})) | set(after.get("packages", {}))):
        a, b = before.get("packages", {}).get(name), after.get("packages", {}).get(name)
        if a != b:
            changed.append(f"{name} {a} -> {b}")
    for field in ("code", "python", "cpu", "cpu_count", "backend", "device_kind", "device_count", "xla_flags"):
        a, b = before.get(field), after.get(field)
        if a != b:
            changed.append(f"{field} {a!r} -> {b!r}")
    return changed
