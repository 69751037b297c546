"""Atomic pytree checkpoints: exact round trip, pruning, interrupted saves, mismatches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, load_latest, save_checkpoint


def _tree(seed: int = 0):
    key = jax.random.PRNGKey(seed)
    return {
        "params": {"w": jax.random.normal(key, (3, 4)), "b": jnp.arange(4, dtype=jnp.float32)},
        "buffer": jnp.full((5, 2, 3), seed, jnp.int8),
        "flags": jnp.array([True, False]),
        "half": jnp.linspace(-1, 1, 7).astype(jnp.float16),
        "key": jax.random.split(key)[0],
        "step": jnp.int32(7 + seed),
    }


def test_round_trip_is_bitwise(tmp_path):
    tree = _tree(1)
    path = save_checkpoint(tmp_path, tree, {"iteration": 3, "note": "x"}, tag=3)
    assert latest_checkpoint(tmp_path) == path
    loaded, meta = load_checkpoint(path, _tree(0))
    assert meta == {"iteration": 3, "note": "x"}
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(loaded)):
        assert np.asarray(a).dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), b)
    # Works with an abstract template too.
    loaded_abstract, _ = load_checkpoint(path, jax.eval_shape(lambda: _tree(0)))
    np.testing.assert_array_equal(loaded_abstract["buffer"], np.asarray(tree["buffer"]))


def test_keeps_only_the_newest(tmp_path):
    for tag in (1, 2, 3, 4):
        save_checkpoint(tmp_path, _tree(tag), {"iteration": tag}, tag=tag, keep=2)
    kept = sorted(p.name for p in tmp_path.glob("ckpt-*"))
    assert kept == ["ckpt-000000000003", "ckpt-000000000004"]
    assert load_checkpoint(latest_checkpoint(tmp_path), _tree(0))[1]["iteration"] == 4


def test_interrupted_save_leaves_previous_checkpoint(tmp_path):
    good = save_checkpoint(tmp_path, _tree(1), {"iteration": 1}, tag=1)
    # A save that died half-way: only a temporary folder exists.
    stale = tmp_path / ".tmp-ckpt-000000000002-123"
    stale.mkdir()
    (stale / "leaf_00000.npy").write_bytes(b"garbage")
    assert latest_checkpoint(tmp_path) == good
    save_checkpoint(tmp_path, _tree(2), {"iteration": 2}, tag=2)
    assert not stale.exists()


def test_mismatched_template_raises(tmp_path):
    path = save_checkpoint(tmp_path, _tree(1), {}, tag=1)
    wrong = _tree(0)
    wrong["buffer"] = jnp.zeros((6, 2, 3), jnp.int8)
    with pytest.raises(ValueError, match="buffer"):
        load_checkpoint(path, wrong)
    missing = _tree(0)
    missing.pop("flags")
    with pytest.raises(ValueError, match="does not match"):
        load_checkpoint(path, missing)


def test_no_checkpoint(tmp_path):
    assert latest_checkpoint(tmp_path) is None


# ---- damage: truncated files, broken LATEST -------------------------------------------------------


def _two_checkpoints(tmp_path):
    old = save_checkpoint(tmp_path, _tree(1), {"iteration": 1}, tag=1)
    new = save_checkpoint(tmp_path, _tree(2), {"iteration": 2}, tag=2)
    return old, new


def _truncate(path, keep_bytes=20):
    path.write_bytes(path.read_bytes()[:keep_bytes])


@pytest.mark.parametrize("damaged", ["leaf_00003.npy", "manifest.json"])
def test_damaged_latest_falls_back_to_the_older_checkpoint(tmp_path, damaged):
    old, new = _two_checkpoints(tmp_path)
    _truncate(new / damaged)
    with pytest.raises(CheckpointError, match=rf"checkpoint .*ckpt-000000000002 is damaged: {damaged}"):
        load_checkpoint(new, _tree(0))
    with pytest.warns(UserWarning, match=rf"{damaged}.*falling back to the older intact checkpoint ckpt-000000000001"):
        tree, meta, folder = load_latest(tmp_path, _tree(0))
    assert folder == old and meta["iteration"] == 1
    np.testing.assert_array_equal(tree["buffer"], np.asarray(_tree(1)["buffer"]))


def test_every_checkpoint_damaged_is_a_clean_error(tmp_path):
    old, new = _two_checkpoints(tmp_path)
    _truncate(old / "leaf_00000.npy")
    _truncate(new / "manifest.json")
    with pytest.raises(CheckpointError, match="no intact checkpoint in .*ckpt-000000000002.*ckpt-000000000001"):
        load_latest(tmp_path, _tree(0))
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        load_latest(tmp_path / "empty", _tree(0))


@pytest.mark.parametrize("content", [b"", b"\xff\xfe garbage", b"ckpt-999"])
def test_empty_or_corrupt_latest_uses_the_newest_folder(tmp_path, content):
    _, new = _two_checkpoints(tmp_path)
    (tmp_path / "LATEST").write_bytes(content)
    with pytest.warns(UserWarning, match="LATEST is empty or names no complete checkpoint"):
        assert latest_checkpoint(tmp_path) == new
    (tmp_path / "LATEST").unlink()  # a crash between the folder's rename and LATEST's: the folder counts
    assert latest_checkpoint(tmp_path) == new


def test_every_file_is_fsynced(tmp_path, monkeypatch):
    import os

    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")), real_fsync(fd)))
    path = save_checkpoint(tmp_path, _tree(1), {}, tag=1)
    names = {os.path.basename(p) for p in synced}
    leaves = {f"leaf_{i:05d}.npy" for i in range(len(jax.tree.leaves(_tree(1))))}
    assert leaves | {"manifest.json", ".LATEST.tmp", tmp_path.name} <= names, names
    assert path.exists()
