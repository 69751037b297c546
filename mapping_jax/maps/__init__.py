"""Seafloor height maps for the simulator: loading, preparing, banks, generation.

Pipeline (paper, sections 2 and 5): a heat-map image or point cloud becomes a
2D height map (`load_heights`), is resized to the simulator's X x Y grid and
quantised to integer heights (`resize`, `quantise`), and a stack of such maps
forms a `MapBank` whose `sample(key)` draws a map in one of its 8 dihedral
orientations (`dihedral`). `TerrainGenerator` is a procedural source that
makes a new map per key inside jit; `LearnedGenerator` does the same with a
small GAN trained on the real training maps (weights shipped). `MapMixture`
draws from several sources by weight; `materialise` turns N generated maps into
a bank and `concat_banks` joins banks, so `mixed_split(params, n)` is the shared
split with n generated maps added to train. Every source draws with `source.sample(key)`.

    bank = default_bank(EnvParams.large())          # 110 shipped real maps
    train, val = shipped_split(params)              # the shared split: 67 train, 40 held out
    draw = train.sample(key)                        # MapDraw(heights, map_id, augmentation)
    gen = TerrainGenerator.from_params(EnvParams.large())
    learned = LearnedGenerator.from_params(EnvParams.large())
    train, val = mixed_split(params, 500)           # 67 real + 500 generated train maps

Command line: `python -m mapping_jax.maps convert ...`, `... preview ...` and `... train-generator ...`
(see `python -m mapping_jax.maps --help`). Shipped data provenance: see
`mapping_jax.maps.bank`.
"""

from mapping_jax.maps.bank import (
    MapBank,
    MapDraw,
    MapMixture,
    augmentations,
    concat_banks,
    default_bank,
    dihedral,
    load_bank,
    materialise,
    shipped_maps,
    shipped_split,
    split_bank,
    validate_source,
)
from mapping_jax.maps.generator import TerrainGenerator
from mapping_jax.maps.learned import LearnedGenerator, mixed_split
from mapping_jax.maps.loaders import (
    MapFormatError,
    fill_holes,
    load_array,
    load_heights,
    load_image,
    load_maps,
    load_xyz,
    points_to_heights,
)
from mapping_jax.maps.transform import prepare_map, quantise, resize

__all__ = [
    "MapBank",
    "MapDraw",
    "LearnedGenerator",
    "MapFormatError",
    "MapMixture",
    "TerrainGenerator",
    "augmentations",
    "concat_banks",
    "default_bank",
    "dihedral",
    "fill_holes",
    "load_array",
    "load_bank",
    "load_heights",
    "load_image",
    "load_maps",
    "load_xyz",
    "materialise",
    "mixed_split",
    "points_to_heights",
    "prepare_map",
    "quantise",
    "resize",
    "shipped_maps",
    "shipped_split",
    "split_bank",
    "validate_source",
]
