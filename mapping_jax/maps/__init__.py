"""Seafloor height maps for the simulator: loading, preparing, banks, generation.

Pipeline (paper, sections 2 and 5): a heat-map image or point cloud becomes a
2D height map (`load_heights`), is resized to the simulator's X x Y grid and
quantised to integer heights (`resize`, `quantise`), and a stack of such maps
forms a `MapBank` whose `sample(key)` draws a map in one of its 8 dihedral
orientations (`dihedral`). `TerrainGenerator` is a procedural source that
makes a new map per key inside jit. Any source works with `sample_map(key, source)`.

    bank = default_bank(EnvParams.large())          # 110 shipped real maps
    train, val = shipped_split(params)              # the shared split: 67 train, 40 held out
    draw = sample_map(key, train)                   # MapDraw(heights, map_id, augmentation)
    gen = TerrainGenerator.from_params(EnvParams.large())

Command line: `python -m mapping_jax.maps convert ...` and `... preview ...`
(see `python -m mapping_jax.maps --help`). Shipped data provenance: see
`mapping_jax.maps.bank`.
"""

from mapping_jax.maps.bank import (
    MapBank,
    MapDraw,
    augmentations,
    default_bank,
    dihedral,
    load_bank,
    sample_map,
    shipped_maps,
    shipped_split,
    split_bank,
    validate_source,
)
from mapping_jax.maps.generator import TerrainGenerator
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
    "MapFormatError",
    "TerrainGenerator",
    "augmentations",
    "default_bank",
    "dihedral",
    "fill_holes",
    "load_array",
    "load_bank",
    "load_heights",
    "load_image",
    "load_maps",
    "load_xyz",
    "points_to_heights",
    "prepare_map",
    "quantise",
    "resize",
    "sample_map",
    "shipped_maps",
    "shipped_split",
    "split_bank",
    "validate_source",
]
