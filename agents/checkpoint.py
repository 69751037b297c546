"""Atomic checkpoints of whole pytrees (training state incl. replay buffer) as .npy per leaf.

    path = save_checkpoint(run_dir / "checkpoints", state, meta={"iteration": 1000})
    state, meta = load_checkpoint(latest_checkpoint(run_dir / "checkpoints"), template=state)

Layout of one checkpoint, a folder `ckpt-<tag>/`:
  manifest.json   leaf key paths, shapes, dtypes and the user's `meta`
  leaf_00000.npy  one file per leaf, in `jax.tree_util` flatten order

Writes go to a hidden temporary folder that is renamed into place only when
complete (an atomic rename on POSIX), then the `LATEST` file is replaced
atomically (temp file + os.replace). An interrupted save leaves the previous
checkpoint intact; stale temporary folders are removed by the next save.
Loading is bitwise exact: arrays are stored in their own dtype (PRNG key
data as uint32).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np

LATEST = "LATEST"
MANIFEST = "manifest.json"


def _key_paths(tree: Any) -> tuple[list[str], list[Any], Any]:
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(path) for path, _ in flat], [leaf for _, leaf in flat], treedef


def save_checkpoint(directory: str | Path, tree: Any, meta: dict[str, Any], tag: str | int, keep: int = 2) -> Path:
    """Write `tree` (any pytree of arrays) and JSON-able `meta` as `directory/ckpt-<tag>`.

    Keeps the newest `keep` checkpoints (by modification order of LATEST
    updates, i.e. sorted tag names). Returns the checkpoint folder.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for stale in directory.glob(".tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    name = f"ckpt-{tag:012d}" if isinstance(tag, int) else f"ckpt-{tag}"
    final = directory / name
    tmp = directory / f".tmp-{name}-{os.getpid()}"
    tmp.mkdir()
    paths, leaves, _ = _key_paths(tree)
    host_leaves = jax.device_get(leaves)
    entries = []
    for i, (path, leaf) in enumerate(zip(paths, host_leaves)):
        array = np.asarray(leaf)
        np.save(tmp / f"leaf_{i:05d}.npy", array, allow_pickle=False)
        entries.append({"path": path, "shape": list(array.shape), "dtype": str(array.dtype)})
    with open(tmp / MANIFEST, "w") as f:
        json.dump({"leaves": entries, "meta": meta}, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    latest_tmp = directory / f".{LATEST}.tmp"
    latest_tmp.write_text(name)
    os.replace(latest_tmp, directory / LATEST)
    checkpoints = sorted(p for p in directory.glob("ckpt-*") if p.is_dir())
    for old in checkpoints[: max(0, len(checkpoints) - keep)]:
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The folder named in `directory/LATEST`, or None if there is no complete checkpoint."""
    directory = Path(directory)
    pointer = directory / LATEST
    if not pointer.exists():
        return None
    path = directory / pointer.read_text().strip()
    return path if (path / MANIFEST).exists() else None


def load_checkpoint(path: str | Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Read a checkpoint into the structure of `template` (a pytree or its `jax.eval_shape`).

    Leaf paths, shapes and dtypes must match the template exactly; the
    returned leaves are NumPy arrays (put them on device with `jax.device_put`).
    """
    path = Path(path)
    with open(path / MANIFEST) as f:
        manifest = json.load(f)
    paths, leaves, treedef = _key_paths(template)
    entries = manifest["leaves"]
    if [e["path"] for e in entries] != paths:
        missing = sorted(set(paths) - {e["path"] for e in entries})
        extra = sorted({e["path"] for e in entries} - set(paths))
        raise ValueError(f"checkpoint {path} does not match the training state: missing {missing[:5]}, extra {extra[:5]}")
    loaded = []
    for i, (entry, leaf) in enumerate(zip(entries, leaves)):
        array = np.load(path / f"leaf_{i:05d}.npy", allow_pickle=False)
        shape, dtype = tuple(np.shape(leaf)), np.dtype(leaf.dtype)
        if array.shape != shape or array.dtype != dtype:
            raise ValueError(
                f"checkpoint leaf {entry['path']} is {array.dtype}{list(array.shape)}, expected {dtype}{list(shape)}"
            )
        loaded.append(array)
    return jax.tree_util.tree_unflatten(treedef, loaded), manifest["meta"]
