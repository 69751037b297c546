"""A learned seafloor generator (a small GAN, as in section 2 of the paper) as a map source.

`LearnedGenerator.from_params(params).sample(key)` draws a latent vector,
runs the shipped generator network on it and returns a new (X, Y) int32 map,
inside jit and vmap, exactly like `MapBank.sample` and `TerrainGenerator.sample`:

    gen = LearnedGenerator.from_params(EnvParams.large())     # shipped weights
    draw = gen.sample(jax.random.key(0))                       # MapDraw, map_id = -1
    obs, state = reset(key, params, gen)

The network makes a (32, 32) relief in [-1, 1]; `sample` resizes it to the
grid (bilinear, so 27 x 27 and other sizes work) and quantises it like the
shipped maps: its minimum becomes `lo`, its maximum `hi`, rounded half up.

Model (DCGAN-style, no normalisation layers, so one map does not depend on the
others in a batch): z (latent) -> dense 4 x 4 x w0 -> three times [nearest
upsample x 2, 3 x 3 conv, leaky ReLU] -> 3 x 3 conv to 1 channel -> tanh.
The discriminator mirrors it with strided convs. Training:
`mapping_jax.maps.train_generator` (command `python -m mapping_jax.maps
train-generator`). The shipped weights file `data/learned_generator.npz`
stores the parameters of the generator (its exponential moving average),
the training config as JSON and the SHA-256 of the training data.
"""

from __future__ import annotations

import importlib.resources
import json
from pathlib import Path
from typing import Any, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from flax.traverse_util import flatten_dict, unflatten_dict

from mapping_jax.maps.bank import MapDraw

RESOLUTION = 32  # the network's output is RESOLUTION x RESOLUTION
SHIPPED_WEIGHTS = "learned_generator.npz"


class Generator(nn.Module):
    """z (B, latent) -> relief (B, 32, 32) float32 in [-1, 1] (low = valley)."""

    widths: Sequence[int] = (64, 32, 16, 8)

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        x = nn.Dense(4 * 4 * self.widths[0])(z).reshape(z.shape[0], 4, 4, self.widths[0])
        x = nn.leaky_relu(x, 0.2)
        for width in self.widths[1:]:
            x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
            x = nn.leaky_relu(nn.Conv(width, (3, 3))(x), 0.2)
        return jnp.tanh(nn.Conv(1, (3, 3))(x)[..., 0])


class Discriminator(nn.Module):
    """relief (B, 32, 32) -> (B,) logits, real > 0."""

    widths: Sequence[int] = (8, 16, 32, 64)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.leaky_relu(nn.Conv(self.widths[0], (3, 3))(x[..., None]), 0.2)
        for width in self.widths[1:]:
            x = nn.leaky_relu(nn.Conv(width, (4, 4), strides=2)(x), 0.2)
        return nn.Dense(1)(x.reshape(x.shape[0], -1))[:, 0]


def quantise_relief(relief: chex.Array, levels: tuple[int, int]) -> chex.Array:
    """(X, Y) float relief -> int32 heights: min -> lo, max -> hi, linear, rounded half up."""
    lo, hi = levels
    r_min, r_max = relief.min(), relief.max()
    scaled = (relief - r_min) / jnp.maximum(r_max - r_min, 1e-6) * (hi - lo)
    return jnp.clip(lo + jnp.floor(scaled + 0.5).astype(jnp.int32), lo, hi)


@struct.dataclass
class LearnedGenerator:
    """A map source: a trained `Generator` network (map_id = -1, augmentation = 0).

    variables: the generator's flax variables ({"params": ...}), the pytree leaves.
    shape: (X, Y) output grid; levels: (lo, hi) integer heights.
    latent: size of the latent vector; widths: the network's channel widths.
    """

    variables: Any
    shape: tuple[int, int] = struct.field(pytree_node=False)
    levels: tuple[int, int] = struct.field(pytree_node=False)
    latent: int = struct.field(pytree_node=False, default=64)
    widths: tuple[int, ...] = struct.field(pytree_node=False, default=(64, 32, 16, 8))

    @classmethod
    def from_params(cls, params, levels: tuple[int, int] | None = None, path: str | Path | None = None) -> "LearnedGenerator":
        """The generator for an `EnvParams` grid and `levels` (default `params.height_range`).

        path: a weights file written by `train-generator` (default: the shipped weights).
        """
        n_x, n_y, _ = params.grid_shape
        return cls.load(path, shape=(n_x, n_y), levels=tuple(levels or params.height_range))

    @classmethod
    def load(cls, path: str | Path | None, shape: tuple[int, int], levels: tuple[int, int]) -> "LearnedGenerator":
        """Read a weights file (None = the shipped one) for maps of `shape` in `levels`."""
        variables, info = load_weights(path)
        model = info["config"]
        lo, hi = (int(v) for v in levels)
        if not lo < hi:
            raise ValueError(f"levels must satisfy lo < hi, got {levels}")
        if min(shape) < 2:
            raise ValueError(f"map shape must be at least 2 x 2, got {shape}")
        return cls(variables=variables, shape=tuple(int(s) for s in shape), levels=(lo, hi),
                   latent=int(model["latent"]), widths=tuple(model["g_widths"]))

    def relief(self, key: chex.PRNGKey) -> chex.Array:
        """(X, Y) float32 relief in [-1, 1] before quantisation (low = valley)."""
        z = jax.random.normal(key, (1, self.latent), jnp.float32)
        relief = Generator(self.widths).apply(self.variables, z)[0]
        if self.shape != (RESOLUTION, RESOLUTION):
            relief = jax.image.resize(relief, self.shape, "linear")
        return relief

    def sample(self, key: chex.PRNGKey) -> MapDraw:
        """A new (X, Y) int32 map with heights in levels, min at lo and max at hi."""
        return MapDraw(
            heights=quantise_relief(self.relief(key), self.levels),
            map_id=jnp.asarray(-1, jnp.int32),
            augmentation=jnp.asarray(0, jnp.int32),
        )


# ---------------------------------------------------------------------------
# Weights files: flat .npz of the parameters + config JSON + training-data hash
# ---------------------------------------------------------------------------


def save_weights(path: str | Path, variables: Any, config: dict, data_sha256: str, train_ids: np.ndarray) -> None:
    """Write generator `variables` with the training `config` (a JSON-able dict) and data provenance."""
    flat = flatten_dict(jax.device_get(variables), sep="/")
    arrays = {f"param/{name}": np.asarray(value, np.float32) for name, value in flat.items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, config=np.asarray(json.dumps(config, sort_keys=True)),
                        data_sha256=np.asarray(data_sha256), train_ids=np.asarray(train_ids, np.int32), **arrays)
    tmp.replace(path)


def load_weights(path: str | Path | None = None) -> tuple[Any, dict]:
    """(variables, info) from a weights file (None = the shipped one).

    info: {"config": the training config dict, "data_sha256": str, "train_ids": (N,) int32
    source ids of the real maps it was trained on}.
    """
    if path is None:
        resource = importlib.resources.files("mapping_jax.maps") / "data" / SHIPPED_WEIGHTS
        handle = resource.open("rb")
    else:
        if not Path(path).is_file():
            raise FileNotFoundError(f"generator weights file not found: {path}")
        handle = open(path, "rb")
    with handle, np.load(handle) as archive:
        missing = {"config", "data_sha256", "train_ids"} - set(archive.files)
        if missing:
            raise ValueError(f"{path or SHIPPED_WEIGHTS}: not a generator weights file (missing {sorted(missing)})")
        flat = {name[len("param/"):]: jnp.asarray(archive[name]) for name in archive.files if name.startswith("param/")}
        info = dict(config=json.loads(str(archive["config"])), data_sha256=str(archive["data_sha256"]),
                    train_ids=np.asarray(archive["train_ids"]))
    return unflatten_dict(flat, sep="/"), info


def mixed_split(params, n_generated: int, key: chex.PRNGKey | None = None, source=None):
    """(train, validation) like `shipped_split`, with `n_generated` generated maps added to train.

    train = the real training maps followed by `materialise(source, n_generated,
    key)` (default source: the shipped `LearnedGenerator` for `params`; default
    key: `jax.random.key(0)`), every map in its 8 orientations, so a learner can
    store `(map_id, augmentation)` and rebuild the map with `train.get`.
    Generated maps have ids -1 - i. validation = the 40 held-out real maps, unchanged.
    """
    from mapping_jax.maps.bank import concat_banks, materialise, shipped_split

    train, validation = shipped_split(params)
    if n_generated == 0:
        return train, validation
    source = LearnedGenerator.from_params(params) if source is None else source
    generated = materialise(source, n_generated, jax.random.key(0) if key is None else key)
    return concat_banks(train, generated.validate(params)), validation
