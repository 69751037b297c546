"""Seeded fuzzing: random bad params, arrays and files give a valid result or a clean error of our own.

"Clean" means a ValueError (MapFormatError is one) raised by a line of mapping_jax itself, never an
exception from inside JAX, NumPy or Pillow, and never another exception type.
"""

from __future__ import annotations

import dataclasses
import math
import traceback
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import mapping_jax
from mapping_jax.maps import MapBank, MapFormatError, load_bank, load_heights
from mapping_jax.types import EnvParams

PACKAGE = Path(mapping_jax.__file__).resolve().parent
FIELDS = [f.name for f in dataclasses.fields(EnvParams)]


def assert_raised_by_us(error: BaseException) -> None:
    """The error is a ValueError and the line that raised it is in the mapping_jax package."""
    assert isinstance(error, ValueError), f"{type(error).__name__}: {error}"
    frame = traceback.extract_tb(error.__traceback__)[-1]
    assert Path(frame.filename).resolve().is_relative_to(PACKAGE), f"raised in {frame.filename}: {error}"


def random_value(rng: np.random.Generator):
    """A value of a random kind: numbers good and bad, strings, sequences, None."""
    kind = rng.integers(12)
    if kind == 0:
        return int(rng.integers(-5, 40))
    if kind == 1:
        return float(rng.normal() * 10.0 ** rng.integers(-2, 4))
    if kind == 2:
        return [math.nan, math.inf, -math.inf, 0.0, -0.0][rng.integers(5)]
    if kind == 3:
        return tuple(int(v) for v in rng.integers(-2, 40, rng.integers(0, 5)))
    if kind == 4:
        return tuple(float(v) for v in rng.uniform(-0.5, 1.5, rng.integers(0, 8)))
    if kind == 5:
        return list(int(v) for v in rng.integers(1, 40, rng.integers(0, 5)))
    if kind == 6:
        return ["planar4", "planar8", "full", "forbid", "terminate", "centre", "random", "", "x"][rng.integers(9)]
    if kind == 7:
        return bool(rng.integers(2))
    if kind == 8:
        return None
    if kind == 9:
        return np.int64(rng.integers(-3, 40))
    if kind == 10:
        return (10 ** int(rng.integers(2, 7)),) * 3
    return (math.nan, 0.9, 0.9)


def test_fuzz_env_params():
    rng = np.random.default_rng(11)
    valid = 0
    for _ in range(300):
        fields = rng.choice(FIELDS, size=rng.integers(1, 4), replace=False)
        overrides = {str(f): random_value(rng) for f in fields}
        try:
            params = EnvParams.large(**overrides)
        except ValueError as error:
            assert_raised_by_us(error)
            # It names the field at fault: an override, or one whose default the overrides made impossible
            # (litter_count 63 on a 6 x 6 grid).
            assert any(name in str(error) for name in FIELDS), (overrides, str(error))
            continue
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"EnvParams.large(**{overrides!r}) raised {type(error).__name__}: {error}")
        valid += 1
        hash(params)
        assert len(params.obs_shape) == 3 and params.n_actions in (4, 8, 12)
        lo, hi = params.height_range
        assert 0 <= lo <= hi < params.grid_shape[2] and math.isfinite(params.discovered_logodds)
    assert 0 < valid < 300  # both outcomes occur


def random_array(rng: np.random.Generator) -> np.ndarray:
    shape = tuple(int(s) for s in rng.integers(0, 9, rng.integers(0, 5)))
    dtype = [np.uint8, np.int16, np.int64, np.float32, np.float64, bool, np.complex64][rng.integers(7)]
    array = (rng.normal(size=shape) * 10).astype(dtype)
    if array.size and np.issubdtype(array.dtype, np.floating) and rng.random() < 0.3:
        array.flat[rng.integers(array.size)] = [np.nan, np.inf][rng.integers(2)]
    return array


def random_file(rng: np.random.Generator, folder: Path, n: int) -> Path:
    suffix = [".xyz", ".npy", ".npz", ".png", ".txt"][rng.integers(5)]
    path = folder / f"case{n}{suffix}"
    kind = rng.integers(3)
    if kind == 0:  # random bytes
        path.write_bytes(rng.integers(0, 256, rng.integers(0, 200)).astype(np.uint8).tobytes())
    elif suffix == ".xyz":  # random point-cloud text: numbers, words, missing fields, NaN
        lines = ["x y z"]
        for _ in range(rng.integers(0, 30)):
            fields = [str(v) for v in np.round(rng.normal(size=rng.integers(1, 5)) * 10, 2)]
            if rng.random() < 0.05:
                fields[0] = ["nan", "inf", "one"][rng.integers(3)]
            lines.append(" ".join(fields))
        path.write_text("\n".join(lines))
    elif suffix == ".npy":
        np.save(path, random_array(rng))
    elif suffix == ".npz":
        np.savez(path, **{["height", "a", "missing"][rng.integers(3)]: random_array(rng) for _ in range(rng.integers(1, 3))})
    elif suffix == ".png":
        array = rng.integers(0, 256, (int(rng.integers(1, 12)), int(rng.integers(1, 12)), 3)).astype(np.uint8)
        Image.fromarray(array if rng.random() < 0.5 else array[..., 0]).save(path)
    else:
        path.write_text("not a map")
    return path


def test_fuzz_map_files(tmp_path):
    rng = np.random.default_rng(12)
    params = EnvParams.small(grid_shape=(8, 8, 24))
    outcomes = {"loaded": 0, "refused": 0}
    for n in range(200):
        path = random_file(rng, tmp_path, n)
        try:
            heights = load_heights(path)
            bank = load_bank(path, params, force=bool(rng.integers(2)))
        except ValueError as error:
            assert_raised_by_us(error)
            assert isinstance(error, MapFormatError) and path.name in str(error), str(error)
            outcomes["refused"] += 1
            continue
        except Exception as error:  # noqa: BLE001
            pytest.fail(f"{path.name} raised {type(error).__name__}: {error}")
        outcomes["loaded"] += 1
        assert heights.ndim in (2, 3) and np.all(np.isfinite(heights))
        assert bank.validate(params) is bank
    assert outcomes["loaded"] > 0 and outcomes["refused"] > 0, outcomes


def test_fuzz_map_banks():
    rng = np.random.default_rng(13)
    params = EnvParams.small(grid_shape=(6, 6, 24), litter_count=10)
    accepted = 0
    for _ in range(200):
        heights = random_array(rng)
        if rng.random() < 0.5:  # often the right shape, with heights around the allowed range
            low, high = int(rng.integers(-1, 3)), int(rng.integers(12, 16))
            heights = rng.integers(low, high, (int(rng.integers(0, 3)), 6, 6)).astype([np.int32, np.float32][rng.integers(2)])
        try:
            MapBank(heights).validate(params)
        except ValueError as error:
            assert_raised_by_us(error)
            continue
        except Exception as error:  # noqa: BLE001
            pytest.fail(f"MapBank of {heights.dtype}{heights.shape} raised {type(error).__name__}: {error}")
        accepted += 1
        assert heights.shape[1:] == (6, 6) and heights.min() >= 0 and heights.max() < params.altitude
    assert accepted > 0
