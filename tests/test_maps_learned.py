"""Tests for the learned generator, mixing sources, materialised banks and the quality measures."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mapping_jax.env import reset
from mapping_jax.maps import (
    LearnedGenerator,
    MapBank,
    MapMixture,
    TerrainGenerator,
    concat_banks,
    materialise,
    mixed_split,
    shipped_split,
)
from mapping_jax.maps import quality
from mapping_jax.maps.__main__ import main as cli_main
from mapping_jax.maps.learned import load_weights
from mapping_jax.maps.train_generator import (
    GeneratorTrainConfig,
    data_sha256,
    diff_augment,
    make_gan,
    train,
    training_images,
    training_maps,
)
from mapping_jax.types import EnvParams

TINY = dict(latent=8, g_widths=(8, 8, 4, 4), d_widths=(4, 4, 8, 8), batch=4, crops=0)


@pytest.fixture(scope="module")
def learned() -> LearnedGenerator:
    return LearnedGenerator.from_params(EnvParams.large())


@pytest.fixture(scope="module")
def batch(learned):
    keys = jax.random.split(jax.random.key(0), 32)
    return keys, jax.jit(jax.vmap(learned.sample))(keys)


# ---------------------------------------------------------------------------
# The sampler
# ---------------------------------------------------------------------------


def test_shapes_range_and_no_nan(learned, batch):
    keys, draws = batch
    heights = np.asarray(draws.heights)
    assert heights.shape == (32, 32, 32) and heights.dtype == np.int32
    lo, hi = EnvParams.large().height_range
    assert np.all(heights.min(axis=(1, 2)) == lo) and np.all(heights.max(axis=(1, 2)) == hi)
    assert np.all(np.asarray(draws.map_id) == -1) and np.all(np.asarray(draws.augmentation) == 0)
    relief = np.asarray(jax.jit(jax.vmap(learned.relief))(keys))
    assert np.all(np.isfinite(relief)) and np.all(np.abs(relief) <= 1.0)


def test_deterministic_per_key_jit_equals_eager_vmap_equals_loop(learned, batch):
    keys, draws = batch
    for i in (0, 7):
        np.testing.assert_array_equal(learned.sample(keys[i]).heights, draws.heights[i])  # eager, one key
        np.testing.assert_array_equal(jax.jit(learned.sample)(keys[i]).heights, draws.heights[i])
    heights = np.asarray(draws.heights)
    assert len({h.tobytes() for h in heights}) == len(heights)
    assert min(np.mean(heights[a] != heights[b]) for a in range(8) for b in range(a)) > 0.2


@pytest.mark.parametrize("preset", ["small", "large"])
def test_any_preset_grid_and_reset_inside_jit_vmap(preset):
    params = EnvParams.preset(preset)
    source = LearnedGenerator.from_params(params)
    keys = jax.random.split(jax.random.key(3), 4)
    obs, states = jax.jit(jax.vmap(lambda k: reset(k, params, source)))(keys)
    n_x, n_y, _ = params.grid_shape
    assert states.heights.shape == (4, n_x, n_y) and obs.shape == (4, n_x + 2, n_y + 2, 5)
    lo, hi = params.height_range
    assert int(states.heights.min()) == lo and int(states.heights.max()) == hi
    np.testing.assert_array_equal(states.heights[2], jax.jit(lambda k: reset(k, params, source))(keys[2])[1].heights)


def test_other_levels_and_bad_arguments():
    source = LearnedGenerator.from_params(EnvParams.large(), levels=(0, 23))
    heights = np.asarray(source.sample(jax.random.key(1)).heights)
    assert heights.min() == 0 and heights.max() == 23
    with pytest.raises(ValueError, match="lo < hi"):
        LearnedGenerator.load(None, shape=(32, 32), levels=(5, 5))
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        LearnedGenerator.load("no/such/file.npz", shape=(32, 32), levels=(3, 13))


def test_shipped_weights_name_the_training_data_and_exclude_held_out_maps():
    """The weights were trained on exactly the 67 training maps: their hash and ids match, no held-out id."""
    variables, info = load_weights()
    maps, ids = training_maps()
    assert info["data_sha256"] == data_sha256(maps, ids)
    np.testing.assert_array_equal(info["train_ids"], ids)
    train, validation = shipped_split(EnvParams.large())
    np.testing.assert_array_equal(ids, np.asarray(train.ids))
    assert not set(np.asarray(validation.ids).tolist()) & set(info["train_ids"].tolist())
    config = GeneratorTrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in info["config"].items()})
    assert config.n_val == 40
    assert sum(np.asarray(x).size for x in jax.tree.leaves(variables)) < 1_000_000  # a few MB at most


# ---------------------------------------------------------------------------
# Mixing and materialising
# ---------------------------------------------------------------------------


def constant_bank(level: int, n: int = 2) -> MapBank:
    heights = np.full((n, 32, 32), level, np.int32)
    heights[:, 0, 0] = 3  # not flat, irrelevant here
    return MapBank(jnp.asarray(heights))


def test_mixture_follows_its_weights_under_jit_and_vmap():
    a, b = constant_bank(5), constant_bank(9)
    keys = jax.random.split(jax.random.key(0), 2000)
    for weights, expected in (([1.0, 0.0], 0.0), ([0.0, 2.0], 1.0), ([1.0, 3.0], 0.75)):
        mix = MapMixture.of((a, b), weights)
        heights = jax.jit(jax.vmap(lambda k: mix.sample(k).heights))(keys)
        share_b = float(jnp.mean(heights[:, 5, 5] == 9))
        assert abs(share_b - expected) < 4 * np.sqrt(expected * (1 - expected) / 2000) + 1e-9, (weights, share_b)
    mix = MapMixture.of((a, b), [1.0, 1.0])
    np.testing.assert_array_equal(mix.sample(keys[1]).heights, jax.jit(mix.sample)(keys[1]).heights)


def test_mixture_of_real_and_generated_sources(learned):
    params = EnvParams.large()
    train, _ = shipped_split(params)
    mix = MapMixture.of((train, learned, TerrainGenerator.from_params(params)), [0.5, 0.25, 0.25])
    draws = jax.jit(jax.vmap(mix.sample))(jax.random.split(jax.random.key(2), 400))
    generated = np.asarray(draws.map_id) == -1
    assert 0.4 < generated.mean() < 0.6
    assert draws.heights.shape == (400, 32, 32)
    with pytest.raises(ValueError, match="one weight per source"):
        MapMixture.of((train, learned), [1.0])
    with pytest.raises(ValueError, match="not all 0"):
        MapMixture.of((train, learned), [0.0, 0.0])


def test_materialise_is_deterministic_and_concat_feeds_the_learner(learned):
    params = EnvParams.large()
    key = jax.random.key(5)
    bank = materialise(learned, 10, key, batch=4)  # three batches, the last one short
    again = materialise(learned, 10, key)
    np.testing.assert_array_equal(bank.heights, again.heights)
    np.testing.assert_array_equal(bank.heights[3], learned.sample(jax.random.split(key, 10)[3]).heights)
    np.testing.assert_array_equal(bank.ids, -1 - np.arange(10))
    train, validation = shipped_split(params)
    mixed = concat_banks(train, bank).validate(params)
    assert mixed.size == train.size + 10 and mixed.augment
    np.testing.assert_array_equal(mixed.get(train.size + 3, 5).heights, bank.get(3, 5).heights)
    np.testing.assert_array_equal(mixed.get(2, 1).heights, train.get(2, 1).heights)
    with pytest.raises(ValueError, match="shapes differ"):
        concat_banks(train, shipped_split(EnvParams.small())[0])


def test_mixed_split_adds_generated_maps_to_train_only():
    params = EnvParams.large()
    train, validation = shipped_split(params)
    mixed_train, mixed_val = mixed_split(params, 6, jax.random.key(1))
    assert mixed_train.size == train.size + 6
    np.testing.assert_array_equal(mixed_train.heights[: train.size], train.heights)
    np.testing.assert_array_equal(mixed_val.heights, validation.heights)
    assert not mixed_val.augment
    same, _ = mixed_split(params, 0)
    np.testing.assert_array_equal(same.heights, train.heights)
    # A learner's validation bank (agents.runs.validation_maps) is this one, without generating its training maps.
    from agents.presets import get_config
    from agents.runs import validation_maps

    stack = get_config("cpu_stack")  # trains on 150 generated maps beside the real ones
    np.testing.assert_array_equal(validation_maps(stack).heights, mixed_val.heights)
    assert not validation_maps(stack).augment and validation_maps(get_config("coverage")) is None


# ---------------------------------------------------------------------------
# Training (tiny, a few steps)
# ---------------------------------------------------------------------------


def test_training_data_are_the_train_split_in_8_orientations():
    maps, ids = training_maps()
    assert len(maps) == 67 and 43 not in ids and 54 not in ids and 93 not in ids
    images = training_images(maps[:2], crops=1, crop_min=0.9, seed=0)
    assert images.shape == (2 * 2 * 8, 32, 32) and images.dtype == np.float32
    assert np.allclose(images.min(axis=(1, 2)), -1) and np.allclose(images.max(axis=(1, 2)), 1)
    np.testing.assert_array_equal(images[1], np.rot90(images[0]))
    np.testing.assert_array_equal(images[4], images[0].T)
    assert data_sha256(maps, ids) != data_sha256(maps[:-1], ids[:-1])


def test_diff_augment_keeps_shape_and_is_differentiable():
    images = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 32, 32)), jnp.float32)
    augment = jax.jit(diff_augment, static_argnums=(2, 3))
    out = augment(jax.random.key(0), images, 0.125, 0.5)
    assert out.shape == images.shape
    assert float(jnp.mean(out == 0.0)) > 0.1  # the cutout and the shifted-in border are zeroed
    grad = jax.jit(jax.grad(lambda x: diff_augment(jax.random.key(0), x, 0.125, 0.5).sum()))(images)
    assert 0 < float(grad.sum()) <= images.size  # each input value moves at most one output cell
    none = augment(jax.random.key(1), images, 0.0, 0.0)
    assert any(np.array_equal(none[0], np.asarray(jnp.rot90(images[0], r))) or
               np.array_equal(none[0], np.asarray(jnp.rot90(images[0], r).T)) for r in range(4))


def test_a_few_training_steps_change_the_weights_and_resume_exactly(tmp_path):
    config = GeneratorTrainConfig(steps=2, **TINY)
    fns = make_gan(config)
    state = fns.init()
    # The images `train` feeds the step (so the runs below reuse its compiled program).
    images = jnp.asarray(training_images(training_maps(config.n_val)[0], config.crops, config.crop_min, config.seed))
    one, metrics = fns.step(state, images)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert int(one.step) == 1
    assert not np.allclose(jax.tree.leaves(one.g_params)[0], jax.tree.leaves(state.g_params)[0])

    straight = train(GeneratorTrainConfig(steps=3, **TINY), tmp_path / "a", checkpoint_every=0, progress=False)
    train(GeneratorTrainConfig(steps=2, **TINY), tmp_path / "b", checkpoint_every=0, progress=False)
    resumed = train(GeneratorTrainConfig(steps=3, **TINY), tmp_path / "b", resume=True, progress=False)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    for name in ("checkpoint.msgpack", "learned_generator.npz", "generator-000003.npz", "preview-000003.png"):
        assert (tmp_path / "b" / name).is_file(), name
    source = LearnedGenerator.load(tmp_path / "b" / "learned_generator.npz", shape=(27, 27), levels=(3, 13))
    assert source.widths == TINY["g_widths"] and source.sample(jax.random.key(0)).heights.shape == (27, 27)
    with pytest.raises(ValueError, match="differs"):
        train(GeneratorTrainConfig(steps=4, **{**TINY, "lr": 1e-3}), tmp_path / "b", resume=True, progress=False)
    assert json.loads((tmp_path / "b" / "config.json").read_text())["steps"] == 3


def test_cli_train_generator_tiny_and_preview_compare(tmp_path, capsys):
    assert cli_main(["train-generator", "--out", str(tmp_path / "run"), "--steps", "1", "--batch", "4",
                     "--tiny", "--no-progress"]) == 0
    assert (tmp_path / "run" / "learned_generator.npz").is_file()
    assert cli_main(["preview", "compare", "-o", str(tmp_path / "compare.png"), "--count", "3"]) == 0
    assert (tmp_path / "compare.png").stat().st_size > 1000
    assert cli_main(["convert", "learned", "--shape", "27", "27", "24", "--count", "2", "-o",
                     str(tmp_path / "learned.npz")]) == 0
    assert np.load(tmp_path / "learned.npz")["height"].shape == (2, 27, 27)


# ---------------------------------------------------------------------------
# Quality measures
# ---------------------------------------------------------------------------


def test_statistics_on_closed_forms():
    ramp = np.add.outer(np.arange(8), np.zeros(8)).astype(int)[None]  # heights 0..7 along x, constant along y
    stats = quality.map_statistics(ramp, (0, 7), deep_layers=2)
    assert stats["mean_height"][0] == pytest.approx(0.5)
    assert stats["slope"][0] == pytest.approx(0.5)  # 1 per cell along x, 0 along y
    assert stats["deep_fraction"][0] == pytest.approx(2 / 8)
    assert stats["valley_size"][0] == pytest.approx(16 / 64)  # the two lowest rows, connected
    split = np.full((1, 8, 8), 7)
    split[0, 0, 0] = split[0, 7, 7] = split[0, 0, 7] = 0
    assert quality.map_statistics(split, (0, 7), deep_layers=1)["valley_size"][0] == pytest.approx(1 / 64)


def test_radial_spectrum_peaks_at_the_wave_frequency():
    x = np.arange(32)
    wave = np.sin(2 * np.pi * 5 * x / 32)[:, None] * np.ones(32)[None, :]
    spectrum = quality.radial_spectrum(wave)
    assert spectrum.shape == (17,) and int(np.argmax(spectrum)) == 5
    smooth = quality.map_statistics(np.stack([np.rint(10 * wave).astype(int)] * 2), (-10, 10))
    assert np.all(np.isfinite(smooth["spectral_slope"]))


def test_ks_and_histogram_distances():
    rng = np.random.default_rng(0)
    a = rng.normal(size=500)
    assert quality.ks_distance(a, a) == 0.0
    assert quality.ks_distance(a, a + 100.0) == 1.0
    assert quality.ks_distance(np.array([0.0, 1.0]), np.array([0.5])) == 0.5
    assert quality.ks_pvalue(0.0, 40, 40) == 1.0
    assert quality.ks_pvalue(0.5, 200, 200) < 1e-6 < quality.ks_pvalue(0.05, 200, 200)
    maps = rng.integers(0, 5, (4, 8, 8))
    assert quality.histogram_distance(maps, maps, (0, 4)) == 0.0
    assert quality.histogram_distance(np.zeros((1, 4, 4)), np.full((1, 4, 4), 4), (0, 4)) == 1.0


def test_nearest_distances_find_rotated_copies():
    rng = np.random.default_rng(1)
    reference = rng.integers(0, 10, (5, 8, 8))
    copies = np.stack([np.rot90(reference[2]), reference[4].T, reference[0]])
    np.testing.assert_array_equal(quality.nearest_distances(copies, reference), 0.0)
    self_excluded = quality.nearest_distances(reference, reference, exclude_self=True)
    assert np.all(self_excluded > 1.0)  # random maps are far apart
    table = quality.compare({"same": reference, "shifted": reference + 3}, reference, (0, 12))
    assert table["same"]["height_histogram"] == 0.0 and table["same"]["slope"] == 0.0
    assert table["shifted"]["mean_height"] == 1.0


def test_train_config_generated_maps_selects_the_mixed_bank():
    from agents.overrides import apply_overrides
    from agents.presets import get_config
    from agents.runs import training_maps as trainer_maps

    config = apply_overrides(get_config("tiny"), ["generated_maps=3"])
    train, validation = trainer_maps(config)
    real_train, real_validation = shipped_split(config.env.params())
    assert train.size == real_train.size + 3
    np.testing.assert_array_equal(np.asarray(train.ids)[-3:], [-1, -2, -3])
    np.testing.assert_array_equal(validation.heights, real_validation.heights)
    with pytest.raises(ValueError, match="generated_maps must be >= 0"):
        apply_overrides(config, ["generated_maps=-1"])
