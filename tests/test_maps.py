"""Tests for mapping_jax.maps: loaders, resize/quantise, dihedral augmentations, banks, CLI."""

from __future__ import annotations

import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from mapping_jax.maps import (
    MapBank,
    MapFormatError,
    augmentations,
    default_bank,
    dihedral,
    fill_holes,
    load_bank,
    load_heights,
    load_maps,
    load_xyz,
    points_to_heights,
    prepare_map,
    quantise,
    resize,
    shipped_maps,
    split_bank,
)
from mapping_jax.maps.__main__ import main as cli_main
from mapping_jax.types import EnvParams

# Small crops of the paper's point clouds (Mateus224/Mapping_Simulator, Env/xyz_env): 12 x 12 columns of
# the integer clouds 109 and 110 at x = 105.., y = 85.. and x = 93.., y = 13.., and a 14 x 14 unit window of
# the float cloud 92 (coordinates rounded to 4 decimals); each with an "x y z" header line.
XYZ_SAMPLES = Path(__file__).resolve().parent / "data" / "xyz_samples"
SAMPLE_ORIGINS = {"109": (105, 85), "110": (93, 13)}


def asymmetric_map(shape=(6, 6), seed=0) -> np.ndarray:
    """Distinct integer heights, so no dihedral transform maps it onto itself."""
    return np.random.default_rng(seed).permutation(shape[0] * shape[1]).reshape(shape).astype(np.int32)


def write_xyz(path: Path, points, header: str = "x y z") -> Path:
    path.write_text(header + "\n" + "\n".join(" ".join(str(v) for v in p) for p in points) + "\n")
    return path


# ---------------------------------------------------------------------------
# Real point clouds
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["109", "110"])
def test_integer_xyz_sample_matches_shipped_map(name):
    heights = load_xyz(XYZ_SAMPLES / f"{name}.xyz")
    points = np.loadtxt(XYZ_SAMPLES / f"{name}.xyz", skiprows=1)
    maps, ids, _ = shipped_maps()
    x0, y0 = SAMPLE_ORIGINS[name]
    # Shipped map cell (i, j) is the column x = i + 1, y = j + 1 of the full cloud, in source voxels (z).
    shipped = maps[list(ids).index(int(name))][x0 - 1 : x0 + 11, y0 - 1 : y0 + 11]
    assert heights.shape == shipped.shape == (12, 12)
    # The crop's lowest z is voxel 0; the shipped maps keep source voxel units (z itself).
    np.testing.assert_array_equal(heights + points[:, 2].min(), shipped.astype(np.float64))


def test_float_xyz_sample_is_voxelised_by_bounding_box():
    points = np.loadtxt(XYZ_SAMPLES / "92.xyz", skiprows=1)
    assert points[:, 2].min() < 0 and not np.all(points == np.round(points))
    heights = load_heights(XYZ_SAMPLES / "92.xyz")
    extent = points.max(axis=0) - points.min(axis=0)
    n_x, n_y, n_z = (int(np.floor(e)) + 1 for e in extent)
    assert heights.shape == (n_x, n_y) == (14, 14)
    assert heights.min() == 0 and heights.max() <= n_z - 1
    assert np.all(heights == np.round(heights))  # voxel indices
    # The deepest point's column is at voxel 0 (terrain = lowest voxel of each column).
    lowest = points[np.argmin(points[:, 2])]
    i = int(np.floor((lowest[0] - points[:, 0].min()) / (extent[0] / (n_x - 1)) + 0.5))
    j = int(np.floor((lowest[1] - points[:, 1].min()) / (extent[1] / (n_y - 1)) + 0.5))
    assert heights[i, j] == 0
    coarse = load_xyz(XYZ_SAMPLES / "92.xyz", voxels=(8, 6, 12))
    assert coarse.shape == (8, 6) and coarse.min() == 0 and coarse.max() <= 11


# ---------------------------------------------------------------------------
# Surface extraction and hole filling
# ---------------------------------------------------------------------------


def test_surface_is_column_minimum_unless_solid_from_common_floor():
    surface = np.array([[3, 1, 2], [0, 2, 4]])
    # Columns hang from the surface up to z = 5: terrain is each column's zmin.
    hanging = [(x, y, z) for x in range(2) for y in range(3) for z in range(surface[x, y], 6)]
    np.testing.assert_array_equal(points_to_heights(np.array(hanging, float)), surface)
    # Solid from a common floor z = 0 up to the surface: terrain is zmax.
    solid = [(x, y, z) for x in range(2) for y in range(3) for z in range(0, surface[x, y] + 1)]
    np.testing.assert_array_equal(points_to_heights(np.array(solid, float)), surface)


def test_fill_holes_uses_nearest_valid_cell():
    heights = np.array([[1.0, 0, 0, 0, 9], [0, 0, 0, 0, 0], [0, 0, 0, 0, 5]])
    valid = np.zeros(heights.shape, bool)
    valid[0, 0] = valid[0, 4] = valid[2, 4] = True
    filled = fill_holes(heights, valid)
    expected = np.array([[1, 1, 1, 9, 9], [1, 1, 1, 9, 9], [1, 1, 5, 5, 5]], float)
    # (0, 2): 2 from (0, 0) and (0, 4): tie, row-major first (0, 0) wins.
    # (2, 2): sqrt(8) from (0, 0), 2 from (2, 4): 5. (1, 3): sqrt(2) from (0, 4) and (2, 4): 9 first.
    np.testing.assert_array_equal(filled, expected)
    assert np.array_equal(fill_holes(heights, np.ones_like(valid)), heights)
    with pytest.raises(ValueError, match="no valid cell"):
        fill_holes(heights, np.zeros_like(valid))


def test_xyz_missing_column_is_filled(tmp_path):
    points = [(x, y, 10 * x + y) for x in range(3) for y in range(3) if (x, y) != (1, 1)]
    heights = load_xyz(write_xyz(tmp_path / "hole.xyz", points))
    assert heights.shape == (3, 3)
    # Nearest valid cells of (1, 1) are its 4 neighbours; row-major first is (0, 1).
    assert heights[1, 1] == heights[0, 1] == 1


def test_npz_missing_value_is_filled(tmp_path):
    height = np.array([[[1, 255, 3], [4, 5, 6]], [[255, 2, 2], [7, 8, 9]]], np.uint8)
    np.savez_compressed(tmp_path / "stack.npz", height=height, missing=255)
    loaded = load_heights(tmp_path / "stack.npz")
    assert loaded.shape == (2, 2, 3) and loaded.max() < 255
    assert loaded[0, 0, 1] == 1 and loaded[1, 0, 0] == 2
    # Without a `missing` entry 255 is an ordinary height.
    np.save(tmp_path / "plain.npy", height[0])
    assert load_heights(tmp_path / "plain.npy")[0, 1] == 255


# ---------------------------------------------------------------------------
# Images and arrays
# ---------------------------------------------------------------------------


def test_grayscale_images_8_and_16_bit(tmp_path):
    values = np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000  # up to 47000: needs 16 bits
    Image.fromarray(values).save(tmp_path / "deep.png")
    np.testing.assert_array_equal(load_heights(tmp_path / "deep.png"), values)
    small = (values // 1000).astype(np.uint8)
    Image.fromarray(small).save(tmp_path / "gray.png")
    np.testing.assert_array_equal(load_heights(tmp_path / "gray.png"), small)
    # A grayscale image saved as RGB (equal channels) is the same height map.
    Image.fromarray(np.repeat(small[..., None], 3, axis=-1)).save(tmp_path / "gray_rgb.png")
    np.testing.assert_array_equal(load_heights(tmp_path / "gray_rgb.png"), small)


def test_array_files_2d_and_3d(tmp_path):
    stack = np.random.default_rng(1).random((3, 5, 4))
    np.save(tmp_path / "stack.npy", stack)
    np.savez(tmp_path / "one.npz", anything=stack[0])
    np.testing.assert_array_equal(load_heights(tmp_path / "stack.npy"), stack)
    np.testing.assert_array_equal(load_heights(tmp_path / "one.npz"), stack[0])
    names = [name for name, _ in load_maps(tmp_path / "stack.npy")]
    assert names == ["stack.npy[0]", "stack.npy[1]", "stack.npy[2]"]


def _bad_inputs(tmp: Path) -> list[tuple[Path, str]]:
    """(file, fragment expected in the error message) for each kind of bad input."""
    cases = []

    def case(name: str, fragment: str, text: str | None = None, array=None, image=None):
        path = tmp / name
        if text is not None:
            path.write_text(text)
        elif array is not None:
            np.save(path, array) if name.endswith(".npy") else np.savez(path, **array)
        else:
            Image.fromarray(image).save(path)
        cases.append((path, fragment))

    case("empty.xyz", "empty file", text="")
    case("header_only.xyz", "no points", text="x y z\n")
    case("two_fields.xyz", "line 3: expected 3 numbers", text="x y z\n1 2 3\n4 5\n")
    case("words.xyz", "line 2: not numbers", text="x y z\n1 two 3\n")
    case("nan.xyz", "non-finite", text="x y z\n0 0 1\n1 1 nan\n")
    case("inf.xyz", "non-finite", text="x y z\n0 0 1\n1 1 inf\n")
    case("single.xyz", "single", text="x y z\n3 4 5\n")
    case("flat.xyz", "all heights are equal", text="x y z\n0 0 2\n0 1 2\n1 0 2\n1 1 2\n")
    case("line.xyz", "same x", text="x y z\n1 0 2\n1 1 3\n1 2 4\n")
    case("vector.npy", "2D map or a 3D stack", array=np.arange(5.0))
    case("four_d.npy", "2D map or a 3D stack", array=np.zeros((2, 2, 2, 2)))
    case("nan.npy", "non-finite", array=np.array([[0.0, np.nan], [1.0, 2.0]]))
    case("flat.npy", "all heights are equal", array=np.full((4, 4), 7.0))
    case("thin.npy", "at least 2 x 2", array=np.arange(5.0)[None, :])
    case("keys.npz", "no 'height' array", array={"a": np.eye(3), "b": np.eye(3)})
    colour = np.zeros((4, 4, 3), np.uint8)
    colour[..., 0] = np.arange(16).reshape(4, 4)
    case("colour.png", "colour image", image=colour)
    case("flat.png", "all heights are equal", image=np.full((4, 4), 9, np.uint8))
    case("fake.png", "not an image", text="this is not a png")
    case("map.txt", "unknown map format", text="1 2 3")
    return cases


def test_bad_inputs_raise_clear_errors(tmp_path):
    cases = _bad_inputs(tmp_path)
    assert len(cases) == 19
    for path, fragment in cases:
        with pytest.raises(MapFormatError) as error:
            load_heights(path)
        message = str(error.value)
        assert isinstance(error.value, ValueError)
        assert path.name in message, message
        assert fragment in message, f"{path.name}: {message!r} lacks {fragment!r}"


def test_missing_file_and_empty_folder(tmp_path):
    with pytest.raises(MapFormatError, match="no such file"):
        load_heights(tmp_path / "absent.xyz")
    (tmp_path / "notes.txt").write_text("no maps here")
    with pytest.raises(MapFormatError, match="no map files"):
        load_maps(tmp_path)


# ---------------------------------------------------------------------------
# Resize and quantise
# ---------------------------------------------------------------------------


def test_quantise_is_monotone_and_hits_the_range():
    heights = np.random.default_rng(2).normal(size=(40, 30)) ** 3
    q = quantise(heights, (3, 13))
    assert q.dtype == np.int32 and q.min() == 3 and q.max() == 13
    order = np.argsort(heights, axis=None)
    assert np.all(np.diff(q.ravel()[order]) >= 0)  # higher never becomes lower
    assert len(np.unique(quantise(np.random.default_rng(3).random((20, 20)), (3, 13)))) == 11  # a spread uses every level
    # An affine change of the source units does not change the result.
    np.testing.assert_array_equal(quantise(5.0 * heights - 7.0, (3, 13)), q)
    with pytest.raises(ValueError, match="flat"):
        quantise(np.ones((3, 3)), (3, 13))
    with pytest.raises(ValueError, match="lo < hi"):
        quantise(heights, (5, 5))


def test_resize_area_and_bilinear():
    block = np.arange(16.0).reshape(4, 4)
    np.testing.assert_allclose(resize(block, (2, 2)), block.reshape(2, 2, 2, 2).mean(axis=(1, 3)))
    np.testing.assert_array_equal(resize(block, (4, 4)), block)
    np.testing.assert_array_equal(resize(block, (4, 4), "bilinear"), block)
    rng = np.random.default_rng(3)
    low = rng.random((120, 121))
    high = low + rng.random((120, 121))  # high >= low everywhere
    for method in ("area", "bilinear"):
        for shape in ((32, 32), (27, 27), (200, 150)):
            small_low, small_high = resize(low, shape, method), resize(high, shape, method)
            assert small_low.shape == shape
            assert np.all(small_low <= small_high + 1e-12)  # monotone filter: valleys stay valleys
            assert low.min() <= small_low.min() and small_low.max() <= low.max()
        ramp = resize(np.add.outer(np.arange(50.0), np.zeros(7)), (13, 3), method)
        assert np.all(np.diff(ramp, axis=0) > 0)
    with pytest.raises(ValueError, match="unknown resize method"):
        resize(block, (2, 2), "cubic")


def test_prepare_map_keeps_the_valley():
    heights = np.full((120, 121), 50.0)
    heights[:, 60:64] = 10.0  # a valley running along x
    heights[10:20, 10:20] = 90.0  # a hill
    prepared = prepare_map(heights, (32, 32), (3, 13))
    assert prepared.min() == 3 and prepared.max() == 13
    valley_columns = np.nonzero(prepared.min(axis=0) == 3)[0]
    assert valley_columns.min() >= 15 and valley_columns.max() <= 17  # 60..64 / 121 * 32
    assert np.all(prepared[:, valley_columns] < prepared[:, :10].min())


# ---------------------------------------------------------------------------
# Dihedral augmentations
# ---------------------------------------------------------------------------


def test_dihedral_matches_numpy_and_gives_8_distinct_maps():
    h = asymmetric_map()
    transformed = [np.asarray(dihedral(jnp.asarray(h), k)) for k in range(8)]
    for k, t in enumerate(transformed):
        expected = np.rot90(h, k % 4)
        np.testing.assert_array_equal(t, expected.T if k >= 4 else expected)
    assert len({t.tobytes() for t in transformed}) == 8
    jitted = jax.jit(dihedral)
    for k in range(8):
        np.testing.assert_array_equal(jitted(jnp.asarray(h), jnp.int32(k)), transformed[k])


def test_dihedral_transforms_form_a_group():
    h = jnp.asarray(asymmetric_map())
    table = {k: np.asarray(dihedral(h, k)).tobytes() for k in range(8)}
    lookup = {v: k for k, v in table.items()}
    pairs = jnp.array(list(itertools.product(range(8), repeat=2)), jnp.int32)
    compose = jax.jit(jax.vmap(lambda ab: dihedral(dihedral(h, ab[0]), ab[1])))
    products = {}
    for (a, b), composed in zip(pairs.tolist(), np.asarray(compose(pairs))):
        assert composed.tobytes() in lookup, f"dihedral({a}) then dihedral({b}) is not one of the 8"
        products[a, b] = lookup[composed.tobytes()]
    for a in range(8):
        assert products[a, 0] == products[0, a] == a  # 0 is the identity
        assert any(products[a, b] == 0 for b in range(8))  # every transform has an inverse
        assert sorted(products[a, b] for b in range(8)) == list(range(8))  # Latin square
    assert any(products[a, b] != products[b, a] for a, b in products)  # not commutative: D4


def test_dihedral_non_square_keeps_shape():
    h = jnp.asarray(asymmetric_map((4, 7)))
    assert augmentations((4, 7)) == (0, 2, 5, 7) and augmentations((5, 5)) == tuple(range(8))
    outputs = {k: np.asarray(dihedral(h, k)) for k in augmentations((4, 7))}
    assert all(o.shape == (4, 7) for o in outputs.values())
    assert len({o.tobytes() for o in outputs.values()}) == 4
    np.testing.assert_array_equal(outputs[5], np.rot90(np.asarray(h), 1).T)
    np.testing.assert_array_equal(outputs[7], np.rot90(np.asarray(h), 3).T)
    with pytest.raises(ValueError, match="non-square"):
        dihedral(h, 1)


# ---------------------------------------------------------------------------
# Banks
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["small", "large"])
def test_default_bank_shapes_and_ranges(preset):
    params = EnvParams.preset(preset)
    bank = default_bank(params, drop_duplicates=False)
    n_x, n_y, _ = params.grid_shape
    lo, hi = params.height_range
    heights = np.asarray(bank.heights)
    assert heights.shape == (110, n_x, n_y) and heights.dtype == np.int32
    assert np.all(heights.min(axis=(1, 2)) == lo) and np.all(heights.max(axis=(1, 2)) == hi)
    assert sorted(np.asarray(bank.ids).tolist()) == [i for i in range(1, 112) if i != 92]
    unique = default_bank(params)  # duplicates are dropped by default
    assert unique.size == 107 and not {43, 54, 93} & set(np.asarray(unique.ids).tolist())
    tall = default_bank(params, levels=(0, 23))
    assert int(tall.heights.min()) == 0 and int(tall.heights.max()) == 23
    with pytest.raises(ValueError, match="levels"):
        default_bank(params, levels=(0, 24))


def test_vmapped_sample_draws_different_real_maps():
    bank = default_bank(EnvParams.large())
    keys = jax.random.split(jax.random.key(0), 64)
    draws = jax.jit(jax.vmap(bank.sample))(keys)
    assert draws.heights.shape == (64, 32, 32) and draws.heights.dtype == jnp.int32
    assert len(set(np.asarray(draws.map_id).tolist())) > 30
    assert set(np.asarray(draws.augmentation).tolist()) == set(range(8))
    assert len({np.asarray(h).tobytes() for h in draws.heights}) > 30
    # Each draw is the bank map in the stated orientation.
    expected = jax.jit(jax.vmap(bank.get))(draws.map_id, draws.augmentation).heights
    np.testing.assert_array_equal(draws.heights, expected)
    fixed = MapBank(heights=bank.heights, augment=False)
    assert not np.any(np.asarray(jax.jit(jax.vmap(fixed.sample))(keys).augmentation))


def test_non_square_bank_samples_shape_preserving_orientations():
    bank = MapBank(heights=jnp.asarray(np.stack([asymmetric_map((4, 7), s) for s in range(3)])))
    draws = jax.jit(jax.vmap(bank.sample))(jax.random.split(jax.random.key(1), 40))
    assert draws.heights.shape == (40, 4, 7)
    assert set(np.asarray(draws.augmentation).tolist()) == {0, 2, 5, 7}


def test_split_and_subset():
    bank = default_bank(EnvParams.large(), drop_duplicates=False)
    train, val = split_bank(bank, 40)
    assert (train.size, val.size) == (70, 40)
    train_ids, val_ids = set(np.asarray(train.ids).tolist()), set(np.asarray(val.ids).tolist())
    assert not train_ids & val_ids and train_ids | val_ids == set(np.asarray(bank.ids).tolist())
    np.testing.assert_array_equal(val.heights, bank.heights[70:])
    shuffled_train, shuffled_val = split_bank(bank, 40, key=jax.random.key(5))
    assert set(np.asarray(shuffled_val.ids).tolist()) != val_ids
    assert shuffled_train.size == 70
    picked = bank.subset([5, 2])
    np.testing.assert_array_equal(picked.heights, bank.heights[jnp.array([5, 2])])
    assert np.asarray(picked.ids).tolist() == [6, 3]
    with pytest.raises(ValueError, match="n_val"):
        split_bank(bank, 110)
    with pytest.raises(ValueError, match="indices"):
        bank.subset([110])


def test_load_bank_from_folder_in_sorted_order(tmp_path):
    rng = np.random.default_rng(4)
    maps = {name: rng.random((20 + n, 25)) * 100 for n, name in enumerate(["c_last", "a_first", "b_middle"])}
    np.save(tmp_path / "c_last.npy", maps["c_last"])
    Image.fromarray((maps["a_first"] * 2.5).astype(np.uint8)).save(tmp_path / "a_first.png")
    write_xyz(tmp_path / "b_middle.xyz", [(x, y, int(maps["b_middle"][x, y])) for x in range(21) for y in range(25)])
    (tmp_path / "README.txt").write_text("ignored")
    params = EnvParams.small()
    bank = load_bank(tmp_path, params)
    assert bank.size == 3 and bank.heights.shape == (3, 27, 27)
    names = [name for name, _ in load_maps(tmp_path)]
    assert names == ["a_first.png", "b_middle.xyz", "c_last.npy"]
    for n, (_, raw) in enumerate(load_maps(tmp_path)):
        np.testing.assert_array_equal(bank.heights[n], prepare_map(raw, (27, 27), params.height_range))
    single = load_bank(tmp_path / "c_last.npy", params)
    np.testing.assert_array_equal(single.heights[0], bank.heights[2])


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def test_cli_convert_folder_and_round_trip(tmp_path):
    out = tmp_path / "xyz_bank.npz"
    assert cli_main(["convert", str(XYZ_SAMPLES), "--shape", "27", "27", "24", "-o", str(out)]) == 0
    with np.load(out) as archive:
        assert archive["height"].shape == (3, 27, 27)
        assert archive["names"].tolist() == ["109.xyz", "110.xyz", "92.xyz"]
        assert archive["levels"].tolist() == [3, 13]
        stored = archive["height"]
    params = EnvParams.small()
    np.testing.assert_array_equal(load_bank(out, params).heights, stored)
    np.testing.assert_array_equal(load_bank(XYZ_SAMPLES, params).heights, stored)


def test_cli_convert_default_and_generated(tmp_path, capsys):
    out = tmp_path / "default.npz"
    assert cli_main(["convert", "default", "--shape", "32", "32", "24", "-o", str(out)]) == 0
    with np.load(out) as archive:
        np.testing.assert_array_equal(archive["height"], default_bank(EnvParams.large(), drop_duplicates=False).heights)
    out = tmp_path / "generated.npz"
    assert cli_main(["convert", "generated", "--shape", "16", "12", "10", "--levels", "1", "8", "--count", "3", "-o", str(out)]) == 0
    with np.load(out) as archive:
        assert archive["height"].shape == (3, 16, 12)
        assert archive["height"].min() == 1 and archive["height"].max() == 8
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["convert", "default", "--shape", "32", "32", "8", "-o", str(tmp_path / "x.npz")])
    assert exit_info.value.code == 2 and capsys.readouterr().err.startswith("error: levels (3, 13) must satisfy")
    bad = tmp_path / "bad.xyz"
    bad.write_text("x y z\n1 2\n")
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["convert", str(bad), "--shape", "8", "8", "24", "-o", str(tmp_path / "y.npz")])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == f"error: {bad}: line 2: expected 3 numbers 'x y z', got 2 field(s): '1 2'\n"


def test_cli_preview_writes_png(tmp_path):
    out = tmp_path / "default.png"
    assert cli_main(["preview", "default", "-o", str(out), "--count", "4", "--columns", "2", "--dpi", "80"]) == 0
    with Image.open(out) as image:
        assert image.format == "PNG" and image.width > 100 and image.height > 100
        pixels = np.asarray(image.convert("RGB")).astype(int)
    # Litter is drawn in pure red on top of the height colours.
    assert np.any((pixels[..., 0] > 200) & (pixels[..., 1] < 60) & (pixels[..., 2] < 60))


def test_bank_validation_names_the_problem():
    params = EnvParams.large()
    good = default_bank(params)
    assert good.validate(params) is good
    with pytest.raises(ValueError, match="env grid"):
        good.validate(EnvParams.small())
    with pytest.raises(ValueError, match="flight"):
        MapBank(heights=good.heights.at[0, 0, 0].set(14)).validate(params)
    with pytest.raises(ValueError, match="integers"):
        MapBank(heights=good.heights.astype(jnp.float32)).validate(params)


# ---------------------------------------------------------------------------
# Degenerate input: refused unless forced
# ---------------------------------------------------------------------------


def test_sparse_point_cloud_is_refused_unless_forced(tmp_path, capsys):
    two_points = write_xyz(tmp_path / "two.xyz", [(0, 0, 0), (31, 31, 5)])
    with pytest.raises(MapFormatError, match=r"two.xyz: 2 point\(s\) leave 100% of the 32 x 32 columns empty"):
        load_heights(two_points)
    heights = load_heights(two_points, force=True)
    assert heights.shape == (32, 32) and set(np.unique(heights)) == {0.0, 5.0}
    # Coarser voxels are the other way out: 2 x 2 columns, 2 of them empty (50%, at the limit).
    assert load_xyz(two_points, voxels=(2, 2, 6)).shape == (2, 2)
    out = tmp_path / "out.npz"
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli_main(["convert", str(two_points), "--shape", "8", "8", "24", "-o", str(out)])
    assert "--force" in capsys.readouterr().err
    assert cli_main(["convert", str(two_points), "--shape", "8", "8", "24", "-o", str(out), "--force"]) == 0
    assert "wrote 1 map of 8 x 8" in capsys.readouterr().out


@pytest.mark.parametrize("channels", [3, 4])
def test_image_shaped_array_is_refused_unless_forced(tmp_path, channels):
    path = tmp_path / "rgb.npy"
    np.save(path, np.random.default_rng(0).integers(0, 255, (20, 24, channels)).astype(np.uint8))
    with pytest.raises(MapFormatError, match=rf"shape \(20, 24, {channels}\) looks like a colour image"):
        load_heights(path)
    assert load_heights(path, force=True).shape == (20, 24, channels)
    with pytest.raises(MapFormatError, match="looks like a colour image"):
        load_bank(path, EnvParams.small())
    assert load_bank(path, EnvParams.small(), force=True).size == 20
    np.save(path, np.random.default_rng(0).integers(0, 255, (3, 24, 24)))  # a real stack of 3 maps
    assert load_heights(path).shape == (3, 24, 24)
