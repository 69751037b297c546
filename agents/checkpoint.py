"""Atomic checkpoints of whole pytrees (training state incl. replay buffer) as .npy per leaf.

    path = save_checkpoint(run_dir / "checkpoints", state, meta={"iteration": 1000})
    state, meta = load_checkpoint(latest_checkpoint(run_dir / "checkpoints"), template=state)

Layout of one checkpoint, a folder `ckpt-<tag>/`:
  manifest.json   leaf key paths, shapes, dtypes and the user's `meta`
  leaf_00000.npy  one file per leaf, in `jax.tree_util` flatten order

Writes go to a hidden temporary folder (every file fsynced) that is renamed
into place only when complete (an atomic rename on POSIX), then the `LATEST`
file is replaced atomically (temp file + os.replace). An interrupted save
leaves the previous checkpoint intact; stale temporary folders are removed by
the next save. Loading is bitwise exact: arrays are stored in their own dtype
(PRNG key data as uint32).

Damage (a truncated leaf or manifest, an empty or corrupt `LATEST`, e.g. after
a crash of the machine or a full disk) raises `CheckpointError` naming the
file; `load_latest` then falls back to the next older intact checkpoint with a
warning, and `LATEST` itself is only a hint: the `ckpt-*` folders are the truth.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

LATEST = "LATEST"
MANIFEST = "manifest.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read (damaged or incomplete); the message names the file."""


def _fsync_path(path: Path) -> None:
    """Flush a file's or a folder's (its entries) data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_synced(path: Path, write) -> None:
    """Create `path`, let `write(file)` fill it, and fsync it before closing."""
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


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
        _write_synced(tmp / f"leaf_{i:05d}.npy", lambda f: np.save(f, array, allow_pickle=False))
        entries.append({"path": path, "shape": list(array.shape), "dtype": str(array.dtype)})
    manifest = json.dumps({"leaves": entries, "meta": meta}, indent=1).encode()
    _write_synced(tmp / MANIFEST, lambda f: f.write(manifest))
    _fsync_path(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    latest_tmp = directory / f".{LATEST}.tmp"
    _write_synced(latest_tmp, lambda f: f.write(name.encode()))
    os.replace(latest_tmp, directory / LATEST)
    _fsync_path(directory)
    checkpoints = sorted(p for p in directory.glob("ckpt-*") if p.is_dir())
    for old in checkpoints[: max(0, len(checkpoints) - keep)]:
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def checkpoints_newest_first(directory: str | Path) -> list[Path]:
    """The complete-looking checkpoint folders (with a manifest), the one `LATEST` names first.

    A missing, empty or corrupt `LATEST` (or one naming a missing folder) is
    ignored with a warning: the folders, newest tag first, are used instead.
    """
    directory = Path(directory)
    folders = sorted((p for p in directory.glob("ckpt-*") if (p / MANIFEST).is_file()), reverse=True)
    pointer = directory / LATEST
    if pointer.exists():
        try:
            named = directory / pointer.read_text().strip()
        except (OSError, UnicodeDecodeError):
            named = None
        if named is not None and named in folders:
            return [named] + [p for p in folders if p != named]
        if folders:
            warnings.warn(f"{pointer} is empty or names no complete checkpoint; using the newest folder, {folders[0].name}",
                          stacklevel=2)
    return folders


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The newest complete-looking checkpoint folder (see `checkpoints_newest_first`), or None."""
    folders = checkpoints_newest_first(directory)
    return folders[0] if folders else None


def _read_manifest(path: Path) -> dict[str, Any]:
    """The parsed manifest of checkpoint folder `path`; CheckpointError naming it if damaged."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
        if not isinstance(manifest.get("leaves"), list) or not isinstance(manifest.get("meta"), dict):
            raise ValueError("no 'leaves' list or 'meta' dict")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as error:
        raise CheckpointError(f"checkpoint {path} is damaged: {MANIFEST}: {error}") from None
    return manifest


def load_checkpoint(path: str | Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Read a checkpoint into the structure of `template` (a pytree or its `jax.eval_shape`).

    Leaf paths, shapes and dtypes must match the template exactly; the
    returned leaves are NumPy arrays (put them on device with `jax.device_put`).
    """
    path = Path(path)
    manifest = _read_manifest(path)
    paths, leaves, treedef = _key_paths(template)
    entries = manifest["leaves"]
    if not all(isinstance(e, dict) and "path" in e for e in entries):
        raise CheckpointError(f"checkpoint {path} is damaged: {MANIFEST}: malformed leaf entries")
    if [e["path"] for e in entries] != paths:
        missing = sorted(set(paths) - {e["path"] for e in entries})
        extra = sorted({e["path"] for e in entries} - set(paths))
        raise ValueError(f"checkpoint {path} does not match the training state: missing {missing[:5]}, extra {extra[:5]}")
    loaded = []
    for i, (entry, leaf) in enumerate(zip(entries, leaves)):
        file = path / f"leaf_{i:05d}.npy"
        try:
            array = np.load(file, allow_pickle=False)
        except (OSError, ValueError, EOFError) as error:
            raise CheckpointError(f"checkpoint {path} is damaged: {file.name}: {error}") from None
        shape, dtype = tuple(np.shape(leaf)), np.dtype(leaf.dtype)
        if array.shape != shape or array.dtype != dtype:
            raise ValueError(
                f"checkpoint leaf {entry['path']} is {array.dtype}{list(array.shape)}, expected {dtype}{list(shape)}"
            )
        loaded.append(array)
    return jax.tree_util.tree_unflatten(treedef, loaded), manifest["meta"]


def load_latest(directory: str | Path, template: Any) -> tuple[Any, dict[str, Any], Path]:
    """(tree, meta, folder) of the newest checkpoint in `directory` that loads intact.

    A damaged checkpoint (`CheckpointError`) is skipped with a warning naming
    it and the problem, and the next older one is tried. Raises
    `CheckpointError` if there is none or none is intact; a checkpoint that is
    intact but does not match `template` raises the ValueError of `load_checkpoint`.
    """
    directory = Path(directory)
    problems = []
    for folder in checkpoints_newest_first(directory):
        try:
            tree, meta = load_checkpoint(folder, template)
        except CheckpointError as error:
            problems.append(str(error))
            continue
        if problems:
            warnings.warn("; ".join(problems) + f"; falling back to the older intact checkpoint {folder.name}",
                          stacklevel=2)
        return tree, meta, folder
    if not problems:
        raise CheckpointError(f"no checkpoint in {directory}")
    raise CheckpointError(f"no intact checkpoint in {directory}: " + "; ".join(problems))
