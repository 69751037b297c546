"""Map banks: a stack of height maps that `reset` draws from.

A map source is any pytree with a `sample(key) -> MapDraw` method that is pure,
jittable and vmappable over keys. Sources:

* `MapBank`: real or loaded maps, each used in its 8 dihedral orientations
  (rotations and mirrors), as the paper augments its training set.
* `mapping_jax.maps.generator.TerrainGenerator`: a fresh procedural map per key.

The env never needs to know where the heights came from.

Building banks (NumPy, outside jit): `default_bank(params)` uses the 110 real
maps shipped in `mapping_jax/maps/data/seafloor_train.npz`; `load_bank(path,
params)` reads your own files (see `mapping_jax.maps.loaders`); `split_bank`
and `MapBank.subset` hold maps out for validation.

Provenance of the shipped maps. They are derived from the public point clouds
that accompany Rosynski & Busoniu, "A Simulator and First Reinforcement
Learning Results for Underwater Mapping" (Sensors 2022; data statement:
repository Mateus224/Mapping_Simulator, folder Env/xyz_env), which were made
from lidar of the Salton Sea (Salton Sea Lidar Collection, OpenTopography) and
from GAN heat maps trained on it. Each cloud N.xyz was voxelised at its integer
coordinates and reduced to the surface height of each column (terrain = lowest
voxel of the column, or the highest for the two clouds that are solid from a
common floor, files 2 and 3); the header line was skipped. The file stores
`height` uint8 [110, 119, 120] in source voxels (0 = lowest, holes filled with
the nearest valid cell), `box` [110, 4] (the part of the frame each map
covers: maps 2, 3 and 4 are about 98 x 99, the rest fill the frame), `ids`
int32 [110] (the source file number N; 92 and the paper's validation maps are
not included) and `duplicate_of` int32 [110] (-1, or the id of an earlier map
that this one repeats: 43 = 42 and 54 = 53 exactly, 93 matches 15 in 97% of
cells). `mapping_jax/maps/data/build_seafloor_train.py` rebuilds it.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

N_DIHEDRAL = 8
SHAPE_PRESERVING_DIHEDRAL = (0, 2, 5, 7)  # identity, half turn and the two axis mirrors
SHIPPED_MAPS = "seafloor_train.npz"


@struct.dataclass
class MapDraw:
    heights: chex.Array  # (X, Y) int32 seafloor heights
    map_id: chex.Array  # () int32 index in the bank, -1 if generated
    augmentation: chex.Array  # () int32 dihedral transform 0..7 that was applied


def dihedral(heights: chex.Array, k: chex.Array) -> chex.Array:
    """Apply dihedral transform k in 0..7 to a square (X, X) map.

    k = r + 4 * f: rotate by r quarter turns (np.rot90 sense), then transpose if f = 1.
    k = 0 is the identity; the 8 transforms are the symmetries of the square and
    composing two of them gives another. Works under jit with a traced k.

    A non-square (X, Y) map keeps its shape only under k in (0, 2, 5, 7)
    (identity, half turn, mirror of the second axis, mirror of the first); for
    such maps k must be one of those (a traced k outside them is mapped to 0).
    """
    n_x, n_y = heights.shape[-2:]
    if n_x == n_y:
        rotations = [lambda h, r=r: jnp.rot90(h, r) for r in range(4)]
        rotated = jax.lax.switch(k % 4, rotations, heights)
        return jnp.where(k >= 4, rotated.T, rotated)
    if isinstance(k, (int, np.integer)) and k not in SHAPE_PRESERVING_DIHEDRAL:
        raise ValueError(f"dihedral transform {k} turns a non-square {heights.shape} map; use one of {SHAPE_PRESERVING_DIHEDRAL}")
    transforms = [
        lambda h: h,
        lambda h: jnp.rot90(h, 2),
        lambda h: h[:, ::-1],  # k = 5: rot90(h, 1).T reverses the second axis
        lambda h: h[::-1, :],  # k = 7: rot90(h, 3).T reverses the first axis
    ]
    branch = jnp.select([k == 2, k == 5, k == 7], [1, 2, 3], 0)
    return jax.lax.switch(branch, transforms, heights)


def augmentations(shape: tuple[int, int]) -> tuple[int, ...]:
    """The dihedral transforms that keep an (X, Y) map's shape: all 8 if square, else 4."""
    return tuple(range(N_DIHEDRAL)) if shape[0] == shape[1] else SHAPE_PRESERVING_DIHEDRAL


@struct.dataclass
class MapBank:
    """N height maps of one shape; a map source drawing a map and an orientation per key.

    heights: (N, X, Y) int32 in the env's height range.
    ids: (N,) int32 identifier of each map in its source (file number for the
      shipped maps, load position otherwise); `MapDraw.map_id` is the index in
      this bank, `ids[map_id]` says which source map it was.
    augment: draw one of the dihedral orientations (8 if square) per sample.
    """

    heights: chex.Array
    ids: chex.Array | None = None
    augment: bool = struct.field(pytree_node=False, default=True)

    def __post_init__(self) -> None:
        if self.ids is None:  # built by a user (a pytree rebuilt by JAX always has its ids)
            shape = tuple(getattr(self.heights, "shape", ()))
            if len(shape) != 3:
                raise ValueError(f"map bank heights must be an array of shape (N, X, Y), got shape {shape}")
            object.__setattr__(self, "ids", jnp.arange(shape[0], dtype=jnp.int32))

    @property
    def size(self) -> int:
        return self.heights.shape[0]

    def validate(self, params) -> "MapBank":
        """Raise a ValueError naming the problem if these maps cannot be used with `params`.

        Checks the map shape against `params.grid_shape`, that every height is
        an integer in 0..altitude-1 (the agent flies above every column), and
        that the bank is not empty. Returns the bank, so it can be chained.
        Heights below `params.height_range` are allowed but cannot be seen from
        the flight altitude (the straight-down ray ends above them).
        """
        heights = np.asarray(self.heights)
        if heights.ndim != 3 or heights.shape[0] == 0:
            raise ValueError(f"map bank must hold heights of shape (N >= 1, X, Y), got {heights.shape}")
        if heights.shape[1:] != tuple(params.grid_shape[:2]):
            raise ValueError(f"maps are {heights.shape[1:]} but the env grid is {params.grid_shape[:2]}; resize them")
        if not np.issubdtype(heights.dtype, np.integer):
            raise ValueError(f"map heights must be integers, got {heights.dtype}; quantise them first")
        low, high = int(heights.min()), int(heights.max())
        if low < 0 or high >= params.altitude:
            raise ValueError(
                f"map heights span {low}..{high} but must lie in 0..{params.altitude - 1} (below the flight "
                f"altitude {params.altitude}); quantise to params.height_range = {params.height_range}"
            )
        return self

    @property
    def map_shape(self) -> tuple[int, int]:
        return tuple(self.heights.shape[1:])

    def sample(self, key: chex.PRNGKey) -> MapDraw:
        """Uniform map index and (if augment) a uniform shape-preserving dihedral transform."""
        key_map, key_aug = jax.random.split(key)
        map_id = jax.random.randint(key_map, (), 0, self.size)
        choices = augmentations(self.map_shape) if self.augment else (0,)
        aug = jnp.asarray(choices, jnp.int32)[jax.random.randint(key_aug, (), 0, len(choices))]
        return self.get(map_id, aug)

    def get(self, map_id: chex.Array, augmentation: chex.Array = 0) -> MapDraw:
        """The map with index `map_id` in orientation `augmentation` (deterministic)."""
        map_id = jnp.asarray(map_id, jnp.int32)
        augmentation = jnp.asarray(augmentation, jnp.int32)
        h = dihedral(self.heights[map_id], augmentation)
        return MapDraw(heights=h.astype(jnp.int32), map_id=map_id, augmentation=augmentation)

    def subset(self, indices) -> "MapBank":
        """A bank of the maps at `indices` (a sequence of ints, in that order), ids kept."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size == 0:
            raise ValueError("subset needs at least one map index")
        if indices.min() < -self.size or indices.max() >= self.size:
            raise ValueError(f"subset indices must be in 0..{self.size - 1}, got {indices.min()}..{indices.max()}")
        return MapBank(heights=self.heights[indices], ids=self.ids[indices], augment=self.augment)


def validate_source(source, params):
    """`source.validate(params)` where the source has one and its arrays are concrete; returns source.

    Every entry point that is handed maps (`reset`, the gymnasium envs, the
    evaluation protocol, the trainer) calls this once, outside the jitted
    step: maps out of the height range would otherwise give silent garbage
    (an agent inside the seafloor, observations outside [-1, 1]). Inside a
    jit trace whose maps are arguments (tracers) nothing can be checked, so
    nothing is: check them where they are handed over.
    """
    check = getattr(source, "validate", None)
    if check is not None:
        try:
            check(params)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            pass
    return source


def split_bank(bank: MapBank, n_val: int, key: chex.PRNGKey | None = None) -> tuple[MapBank, MapBank]:
    """Split a bank into (train, validation) with `n_val` held-out maps.

    Without a key the validation maps are the last `n_val` (deterministic);
    with a key they are a uniformly random choice. Train keeps the rest, in order.
    """
    if not 0 < n_val < bank.size:
        raise ValueError(f"n_val must be in 1..{bank.size - 1} for a bank of {bank.size} maps, got {n_val}")
    if key is None:
        order = np.arange(bank.size)
    else:
        order = np.asarray(jax.random.permutation(key, bank.size))
    val = np.sort(order[bank.size - n_val :])
    train = np.sort(order[: bank.size - n_val])
    return bank.subset(train), bank.subset(val)


# ---------------------------------------------------------------------------
# Building banks from data (NumPy, outside jit)
# ---------------------------------------------------------------------------


def _levels_for(params, levels: tuple[int, int] | None) -> tuple[int, int]:
    lo, hi = (int(v) for v in (levels if levels is not None else params.height_range))
    z = params.grid_shape[2]
    if not 0 <= lo < hi <= z - 1:
        raise ValueError(f"levels must satisfy 0 <= lo < hi <= Z - 1 = {z - 1}, got {(lo, hi)}")
    return lo, hi


def shipped_maps() -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The shipped real maps at native resolution, cropped to their data.

    Returns (maps, ids, duplicate_of): a list of 110 uint8 (H, W) height maps
    in source voxels (mostly 119 x 120), their source file numbers, and -1 or
    the id of the earlier map each one repeats.
    """
    resource = importlib.resources.files("mapping_jax.maps") / "data" / SHIPPED_MAPS
    with resource.open("rb") as handle, np.load(handle) as archive:
        heights, boxes = archive["height"], archive["box"]
        ids, duplicate_of = archive["ids"], archive["duplicate_of"]
    maps = [h[x0:x1, y0:y1] for h, (x0, x1, y0, y1) in zip(heights, boxes)]
    return maps, ids, duplicate_of


@functools.lru_cache(maxsize=16)
def _shipped_prepared(shape: tuple[int, int], levels: tuple[int, int], drop_duplicates: bool):
    from mapping_jax.maps.transform import prepare_map

    maps, ids, duplicate_of = shipped_maps()
    keep = [n for n in range(len(maps)) if not (drop_duplicates and duplicate_of[n] >= 0)]
    prepared = np.stack([prepare_map(maps[n], shape, levels) for n in keep])
    prepared.setflags(write=False)
    return prepared, ids[keep].astype(np.int32)


def default_bank(params, levels: tuple[int, int] | None = None, augment: bool = True, drop_duplicates: bool = True) -> MapBank:
    """The shipped real maps resized to params' X x Y and quantised to `levels`.

    Args:
      params: an `EnvParams` (uses `grid_shape` and `height_range`).
      levels: (lo, hi) heights; default `params.height_range`. Each map's
        minimum becomes lo and its maximum hi.
      augment: draw the 8 dihedral orientations in `sample`.
      drop_duplicates: leave out maps 43, 54 and 93, which repeat maps 42, 53 and 15
        (107 maps instead of 110), so a train/validation split cannot leak. On by default.
    Returns:
      MapBank with heights (N, X, Y) int32 and ids = source file numbers.
    """
    n_x, n_y, _ = params.grid_shape
    heights, ids = _shipped_prepared((n_x, n_y), _levels_for(params, levels), drop_duplicates)
    return MapBank(heights=jnp.asarray(heights), ids=jnp.asarray(ids), augment=augment)


def load_bank(path: str | Path, params, levels: tuple[int, int] | None = None, augment: bool = True, **load_options) -> MapBank:
    """Maps from a file or a folder (its map files in sorted name order) as a bank.

    Every map is resized to params' X x Y (area average) and quantised to
    `levels` (default `params.height_range`). `load_options` (e.g. `voxels`, `force`,
    `missing`) go to `mapping_jax.maps.loaders.load_heights`. ids are load positions.
    """
    from mapping_jax.maps.loaders import MapFormatError, load_maps
    from mapping_jax.maps.transform import prepare_map

    n_x, n_y, _ = params.grid_shape
    lo_hi = _levels_for(params, levels)
    prepared = []
    for name, heights in load_maps(path, **load_options):
        try:
            prepared.append(prepare_map(heights, (n_x, n_y), lo_hi))
        except ValueError as error:
            raise MapFormatError(name, f"cannot resize to {(n_x, n_y)} and quantise to {lo_hi}: {error}") from None
    return MapBank(heights=jnp.asarray(np.stack(prepared)), augment=augment)


VALIDATION_MAPS = 40  # section 5: 40 held-out validation maps


def shipped_split(params, n_val: int = VALIDATION_MAPS) -> tuple[MapBank, MapBank]:
    """(train, validation) banks of the shipped real maps: the split every agent shares.

    The 3 maps that repeat others are dropped (107 left), so no validation map
    has a twin in training; validation = the last `n_val` (deterministic), drawn
    in orientation 0 only; train = the others, drawn in their 8 dihedral
    orientations. Trainers draw from `shipped_split(params)[0]`, evaluations use `[1]`.
    """
    train, validation = split_bank(default_bank(params, drop_duplicates=True, augment=True), n_val=n_val)
    return train, dataclasses.replace(validation, augment=False)


# ---------------------------------------------------------------------------
# Mixing sources, and materialising generated maps into a bank
# ---------------------------------------------------------------------------


@struct.dataclass
class MapMixture:
    """A map source that draws from one of several sources, chosen per key with given weights.

    sources: a tuple of map sources with the same map shape (e.g. a `MapBank`
      of real maps and a `LearnedGenerator`); weights: (S,) non-negative floats,
      normalised here. The draw keeps the chosen source's `map_id` and
      `augmentation` (so -1 for generated maps): a learner that rebuilds states
      from `get(map_id, aug)` needs a bank instead (`materialise` + `concat_banks`).
    """

    sources: tuple
    weights: chex.Array

    @classmethod
    def of(cls, sources, weights) -> "MapMixture":
        """Check and normalise: one weight per source, all >= 0, their sum > 0."""
        sources = tuple(sources)
        weights = np.asarray(weights, np.float64).reshape(-1)
        if len(sources) == 0 or weights.shape != (len(sources),):
            raise ValueError(f"MapMixture needs one weight per source, got {weights.size} weights for {len(sources)} sources")
        if not np.all(np.isfinite(weights)) or weights.min() < 0 or weights.sum() <= 0:
            raise ValueError(f"MapMixture weights must be finite, >= 0 and not all 0, got {weights.tolist()}")
        return cls(sources=sources, weights=jnp.asarray(weights / weights.sum(), jnp.float32))

    def sample(self, key: chex.PRNGKey) -> MapDraw:
        """Pick a source with probability `weights`, then `source.sample` with an independent key."""
        key_pick, key_map = jax.random.split(key)
        pick = jax.random.choice(key_pick, len(self.sources), p=self.weights)
        branches = [lambda k, s=s: s.sample(k) for s in self.sources]
        return jax.lax.switch(pick, branches, key_map)


def materialise(source, n: int, key: chex.PRNGKey, batch: int = 256) -> MapBank:
    """A bank of `n` maps drawn from `source` (deterministic from `key`, augment on).

    Map i is `source.sample(jax.random.split(key, n)[i])`; drawn `batch` at a
    time with a jitted vmap. ids are -1 - i (negative: not a shipped file number).
    """
    if n < 1:
        raise ValueError(f"materialise needs n >= 1 maps, got {n}")
    keys = jax.random.split(key, n)
    draw = jax.jit(jax.vmap(lambda k: source.sample(k).heights))
    heights = np.concatenate([np.asarray(draw(keys[i : i + batch])) for i in range(0, n, batch)])
    return MapBank(heights=jnp.asarray(heights, jnp.int32), ids=-1 - jnp.arange(n, dtype=jnp.int32), augment=True)


def concat_banks(*banks: MapBank) -> MapBank:
    """One bank holding the maps of `banks` in order (same map shape; ids kept, augment of the first)."""
    if not banks:
        raise ValueError("concat_banks needs at least one bank")
    shapes = {bank.map_shape for bank in banks}
    if len(shapes) > 1:
        raise ValueError(f"concat_banks: the banks' map shapes differ: {sorted(shapes)}")
    return MapBank(
        heights=jnp.concatenate([jnp.asarray(b.heights, jnp.int32) for b in banks]),
        ids=jnp.concatenate([jnp.asarray(b.ids, jnp.int32) for b in banks]),
        augment=banks[0].augment,
    )
