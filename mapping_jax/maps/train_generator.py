"""Train the learned seafloor generator (`mapping_jax.maps.learned`) on the shipped training maps.

    python -m mapping_jax.maps train-generator --out runs/gan --steps 2000
    python -m mapping_jax.maps train-generator --out runs/gan --steps 4000 --resume   # continue exactly

Data: the real maps of the training split only (`shipped_split`: the 3
duplicates dropped, the last 40 held out; 67 maps). Each native map (about
119 x 120) gives its full frame and `crops` random square windows of at least
`crop_min` of its side, each area-resized to 32 x 32 and rescaled to [-1, 1]
(min -> -1, max -> 1), in all 8 dihedral orientations. The SHA-256 of the
training maps (their native uint8 heights and ids) goes into the weights file.

Guards against memorising a few hundred images: DiffAugment (Zhao et al.
2020: the same random, differentiable translation, cutout and dihedral
transform applied to real and generated maps before the discriminator, in both
players' losses), an R1 gradient penalty on real maps, and an exponential
moving average of the generator's weights (the weights that are shipped).
Loss: the non-saturating logistic GAN loss; Adam for both players.

The step key is a fold-in of the step number into the seed's key, so a resumed run (`--resume`
restores `checkpoint.msgpack`) continues exactly as an uninterrupted one.
The run folder gets `checkpoint.msgpack` and `generator-<step>.npz` (weights
of the moving average) every `--checkpoint-every` steps, a preview sheet
`preview-<step>.png` (real training maps above, generated below) and, at the
end, `learned_generator.npz`. To ship a new model, copy that file to
`mapping_jax/maps/data/learned_generator.npz`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from mapping_jax.maps.bank import VALIDATION_MAPS, dihedral, shipped_maps
from mapping_jax.maps.learned import RESOLUTION, Discriminator, Generator, LearnedGenerator, save_weights
from mapping_jax.maps.transform import resize

CHECKPOINT = "checkpoint.msgpack"
FINAL_WEIGHTS = "learned_generator.npz"


@dataclasses.dataclass(frozen=True)
class GeneratorTrainConfig:
    """Everything that defines a training run (stored in the weights file)."""

    latent: int = 64
    g_widths: tuple[int, ...] = (64, 32, 16, 8)
    d_widths: tuple[int, ...] = (8, 16, 32, 64)
    steps: int = 2000
    batch: int = 32
    lr: float = 2e-4
    beta1: float = 0.5
    beta2: float = 0.99
    r1: float = 0.1  # R1 penalty weight (gamma / 2 * E|grad D(real)|^2)
    ema: float = 0.999  # moving-average decay, reached after a warm-up of min(ema, (1 + t) / (10 + t))
    translate: float = 0.125  # DiffAugment: shift up to this fraction of the size
    cutout: float = 0.5  # DiffAugment: side of the zeroed square, fraction of the size
    crops: int = 3  # random crops per map, besides the full frame
    crop_min: float = 0.85
    n_val: int = VALIDATION_MAPS
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("latent", "steps", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"GeneratorTrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if len(self.g_widths) != 4 or len(self.d_widths) != 4:
            raise ValueError("g_widths and d_widths need 4 entries each (4 -> 8 -> 16 -> 32 cells)")
        if not 0.0 < self.crop_min <= 1.0:
            raise ValueError(f"GeneratorTrainConfig.crop_min must be in (0, 1], got {self.crop_min}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------
# Data (NumPy)
# ---------------------------------------------------------------------------


def training_maps(n_val: int = VALIDATION_MAPS) -> tuple[list[np.ndarray], np.ndarray]:
    """The native shipped maps of the training split: (list of uint8 (H, W) maps, (N,) ids).

    Same rule as `shipped_split`: duplicates dropped, the last `n_val` held out.
    """
    maps, ids, duplicate_of = shipped_maps()
    keep = [n for n in range(len(maps)) if duplicate_of[n] < 0]
    if not 0 < n_val < len(keep):
        raise ValueError(f"n_val must be in 1..{len(keep) - 1}, got {n_val}")
    train = keep[: len(keep) - n_val]
    return [maps[n] for n in train], ids[train].astype(np.int32)


def data_sha256(maps: list[np.ndarray], ids: np.ndarray) -> str:
    """SHA-256 of a list of uint8 maps (shapes and bytes) and their ids: names the training data."""
    digest = hashlib.sha256(np.asarray(ids, np.int32).tobytes())
    for heights in maps:
        digest.update(np.asarray(heights.shape, np.int64).tobytes())
        digest.update(np.ascontiguousarray(heights, np.uint8).tobytes())
    return digest.hexdigest()


def to_unit(heights: np.ndarray) -> np.ndarray:
    """Rescale a map linearly so its min is -1 and its max +1 (float32)."""
    heights = np.asarray(heights, np.float64)
    low, high = heights.min(), heights.max()
    return (2.0 * (heights - low) / max(high - low, 1e-9) - 1.0).astype(np.float32)


def training_images(maps: list[np.ndarray], crops: int, crop_min: float, seed: int) -> np.ndarray:
    """(N * (1 + crops) * 8, 32, 32) float32 images in [-1, 1]: frames and crops in 8 orientations."""
    rng = np.random.default_rng(seed)
    frames = []
    for heights in maps:
        frames.append(resize(heights, (RESOLUTION, RESOLUTION)))
        for _ in range(crops):
            side = int(round(min(heights.shape) * rng.uniform(crop_min, 1.0)))
            x0 = rng.integers(0, heights.shape[0] - side + 1)
            y0 = rng.integers(0, heights.shape[1] - side + 1)
            frames.append(resize(heights[x0 : x0 + side, y0 : y0 + side], (RESOLUTION, RESOLUTION)))
    units = [to_unit(f) for f in frames if f.max() > f.min()]
    # The 8 transforms of `dihedral` (k = r + 4 f: r quarter turns, then a transpose if f = 1), in NumPy.
    return np.stack([np.rot90(u, k % 4).T if k >= 4 else np.rot90(u, k) for u in units for k in range(8)])


# ---------------------------------------------------------------------------
# DiffAugment (jnp, differentiable in the images)
# ---------------------------------------------------------------------------


def diff_augment(key: chex.PRNGKey, images: chex.Array, translate: float, cutout: float) -> chex.Array:
    """(B, S, S) -> (B, S, S): per image a random dihedral transform, shift (zero fill) and zeroed square."""
    size = images.shape[-1]
    shift, hole = int(round(translate * size)), int(round(cutout * size))

    def one(key, image):
        k_dih, k_shift, k_hole = jax.random.split(key, 3)
        image = dihedral(image, jax.random.randint(k_dih, (), 0, 8))
        dx, dy = jax.random.randint(k_shift, (2,), -shift, shift + 1)
        padded = jnp.pad(image, shift)
        image = jax.lax.dynamic_slice(padded, (shift + dx, shift + dy), (size, size))
        x0, y0 = jax.random.randint(k_hole, (2,), 0, size) - hole // 2  # a hole x hole square, clipped by the border
        i, j = jnp.arange(size)[:, None], jnp.arange(size)[None, :]
        inside = (i >= x0) & (i < x0 + hole) & (j >= y0) & (j < y0 + hole)
        return jnp.where(inside, 0.0, image)

    return jax.vmap(one)(jax.random.split(key, images.shape[0]), images)


# ---------------------------------------------------------------------------
# Training step
# ---------------------------------------------------------------------------


class GanState(NamedTuple):
    step: chex.Array
    g_params: Any
    d_params: Any
    ema_params: Any
    g_opt: Any
    d_opt: Any


class GanFns(NamedTuple):
    init: Any  # () -> GanState
    step: Any  # (GanState, images (N, 32, 32)) -> (GanState, metrics dict)


def make_gan(config: GeneratorTrainConfig) -> GanFns:
    """Jitted init and training step for `config`; step n uses the key fold_in(split(key(seed))[1], n).

    The functions do not depend on `config.steps`, so runs that differ only in it share one compilation.
    """
    return _make_gan(dataclasses.replace(config, steps=1))


@functools.lru_cache(maxsize=8)
def _make_gan(config: GeneratorTrainConfig) -> GanFns:
    generator, discriminator = Generator(config.g_widths), Discriminator(config.d_widths)
    optimiser = optax.adam(config.lr, b1=config.beta1, b2=config.beta2)
    init_key, base_key = jax.random.split(jax.random.key(config.seed))

    def init() -> GanState:
        k_g, k_d = jax.random.split(init_key)
        g_params = generator.init(k_g, jnp.zeros((1, config.latent)))
        d_params = discriminator.init(k_d, jnp.zeros((1, RESOLUTION, RESOLUTION)))
        return GanState(jnp.int32(0), g_params, d_params, g_params, optimiser.init(g_params), optimiser.init(d_params))

    def augment(key, images):
        return diff_augment(key, images, config.translate, config.cutout)

    def d_loss(d_params, g_params, real, key):
        k_z, k_real, k_fake = jax.random.split(key, 3)
        fake = generator.apply(g_params, jax.random.normal(k_z, (config.batch, config.latent)))
        real_aug = augment(k_real, real)
        logits_real = discriminator.apply(d_params, real_aug)
        logits_fake = discriminator.apply(d_params, augment(k_fake, fake))
        gan = jnp.mean(jax.nn.softplus(-logits_real)) + jnp.mean(jax.nn.softplus(logits_fake))
        grad_real = jax.grad(lambda x: discriminator.apply(d_params, x).sum())(real_aug)
        r1 = jnp.mean(jnp.sum(grad_real**2, axis=(1, 2)))
        return gan + config.r1 * r1, dict(d_loss=gan, r1=r1, d_real=jnp.mean(logits_real), d_fake=jnp.mean(logits_fake))

    def g_loss(g_params, d_params, key):
        k_z, k_aug = jax.random.split(key)
        fake = generator.apply(g_params, jax.random.normal(k_z, (config.batch, config.latent)))
        return jnp.mean(jax.nn.softplus(-discriminator.apply(d_params, augment(k_aug, fake))))

    @jax.jit
    def step(state: GanState, images: chex.Array):
        key = jax.random.fold_in(base_key, state.step)
        k_batch, k_d, k_g = jax.random.split(key, 3)
        real = images[jax.random.randint(k_batch, (config.batch,), 0, images.shape[0])]
        (_, metrics), d_grads = jax.value_and_grad(d_loss, has_aux=True)(state.d_params, state.g_params, real, k_d)
        d_updates, d_opt = optimiser.update(d_grads, state.d_opt)
        d_params = optax.apply_updates(state.d_params, d_updates)
        g_value, g_grads = jax.value_and_grad(g_loss)(state.g_params, d_params, k_g)
        g_updates, g_opt = optimiser.update(g_grads, state.g_opt)
        g_params = optax.apply_updates(state.g_params, g_updates)
        decay = jnp.minimum(config.ema, (1.0 + state.step) / (10.0 + state.step))  # warm-up: early weights fade fast
        ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, g_params)
        return GanState(state.step + 1, g_params, d_params, ema, g_opt, d_opt), dict(metrics, g_loss=g_value)

    return GanFns(init=jax.jit(init), step=step)


# ---------------------------------------------------------------------------
# The run: progress bar, checkpoints, preview sheets, weights
# ---------------------------------------------------------------------------


def source_of(config: GeneratorTrainConfig, ema_params: Any, levels: tuple[int, int] = (3, 13)) -> LearnedGenerator:
    """A 32 x 32 map source from the moving-average weights of a run."""
    return LearnedGenerator(variables=ema_params, shape=(RESOLUTION, RESOLUTION), levels=levels,
                            latent=config.latent, widths=tuple(config.g_widths))


def write_preview(path: Path, config: GeneratorTrainConfig, state: GanState, maps: list[np.ndarray], count: int = 8) -> None:
    """A sheet of `count` real training maps above `count` maps of the moving-average generator."""
    from mapping_jax.maps.figures import comparison_sheet
    from mapping_jax.maps.transform import prepare_map

    levels = (3, 13)
    real = np.stack([prepare_map(m, (RESOLUTION, RESOLUTION), levels) for m in maps[:count]])
    keys = jax.random.split(jax.random.key(12345), count)
    fake = np.asarray(jax.vmap(source_of(config, state.ema_params, levels).sample)(keys).heights)
    comparison_sheet([("real (training)", real), (f"generated, step {int(state.step)}", fake)], levels, path)


def train(config: GeneratorTrainConfig, out: str | Path, resume: bool = False, checkpoint_every: int = 500,
          progress: bool = True) -> GanState:
    """Train (or continue) into folder `out`; returns the final state and writes `learned_generator.npz`."""
    from tqdm.auto import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    maps, ids = training_maps(config.n_val)
    images = jnp.asarray(training_images(maps, config.crops, config.crop_min, config.seed))
    digest = data_sha256(maps, ids)
    fns = make_gan(config)
    state = fns.init()
    if resume:
        saved = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else None
        if saved is not None and {k: v for k, v in saved.items() if k != "steps"} != {
            k: v for k, v in json.loads(json.dumps(config.to_dict())).items() if k != "steps"
        }:
            raise ValueError(f"--resume: {out}/config.json differs from this run's config (only steps may change)")
        if not (out / CHECKPOINT).exists():
            raise FileNotFoundError(f"--resume: no {CHECKPOINT} in {out}")
        state = serialization.from_bytes(state, (out / CHECKPOINT).read_bytes())
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=1))

    def save(state: GanState) -> None:
        step = int(state.step)
        tmp = out / (CHECKPOINT + ".tmp")
        tmp.write_bytes(serialization.to_bytes(jax.device_get(state)))
        tmp.replace(out / CHECKPOINT)
        save_weights(out / f"generator-{step:06d}.npz", state.ema_params, config.to_dict(), digest, ids)
        write_preview(out / f"preview-{step:06d}.png", config, state, maps)

    bar = tqdm(total=config.steps, initial=int(state.step), unit="step", disable=not progress, dynamic_ncols=True,
               desc="train-generator")
    try:
        while int(state.step) < config.steps:
            state, metrics = fns.step(state, images)
            bar.update(1)
            if int(state.step) % 25 == 0:
                bar.set_postfix({k: f"{float(v):.3f}" for k, v in metrics.items()})
            if checkpoint_every and int(state.step) % checkpoint_every == 0:
                save(state)
    finally:
        bar.close()
    save(state)
    save_weights(out / FINAL_WEIGHTS, state.ema_params, config.to_dict(), digest, ids)
    return state
