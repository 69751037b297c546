"""Atomic pytree checkpoints: exact round trip, pruning, interrupted saves, mismatches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint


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
