"""Read seafloor height maps from files: point clouds, heat-map images, arrays.

Every loader returns raw heights as float64 in the source's own units (voxel
index for point clouds, grey level for images, the stored values for arrays),
indexed `heights[i, j]` with i the first grid axis (x; image row) and j the
second (y; image column). Low values are valleys. Holes are filled, so every
cell holds a finite number. `mapping_jax.maps.transform` then resizes and
quantises the map for the simulator.

Formats (chosen by file suffix, see `load_heights`):

* `.xyz` point clouds (the format of the paper's data, Mateus224/Mapping_Simulator,
  Env/xyz_env): a header line, then one "x y z" point per line. The cloud is
  voxelised by its bounding box: voxel centres run from the minimum to the
  maximum coordinate of each axis with n_x, n_y, n_z voxels (default: one per
  unit of extent, which is exact for the integer voxel clouds). Each occupied
  (x, y) column is a contiguous run z in [zmin, zmax]: the terrain is zmin,
  except in clouds whose zmin is the same in every column (solid from a common
  floor), where it is zmax. Columns without points are holes.
* Heat-map images (PNG, TIFF, ... anything Pillow reads): intensity is height.
  8- and 16-bit grayscale, float TIFF, and RGB images whose three channels are
  equal are accepted; colour images with distinct channels are rejected.
* `.npy` / `.npz` arrays: a 2D map or a 3D stack (N, H, W). In `.npz` the key
  `height` is used, else the single array stored. A scalar `missing` entry in
  the `.npz` (e.g. 255 in uint8 `seafloor_train.npz`) marks holes.

Holes are filled with the value of the nearest valid cell (Euclidean distance
in cells; ties broken by row-major order). Bad input raises `MapFormatError`, a
`ValueError` whose message names the file and the problem.

Degenerate input that would load but make a meaningless map is refused unless
`force=True`: a point cloud whose columns are more than half empty (the map
would be mostly hole filling, e.g. a few points over a large box; choose
coarser `voxels`), and a 3D array of shape (H, W, 3) or (H, W, 4), which is a
colour image's layout rather than a stack (N, H, W) of maps.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".gif", ".pgm", ".ppm", ".webp")
ARRAY_SUFFIXES = (".npy", ".npz")
POINT_CLOUD_SUFFIXES = (".xyz",)
SUPPORTED_SUFFIXES = POINT_CLOUD_SUFFIXES + ARRAY_SUFFIXES + IMAGE_SUFFIXES

MAX_VOXELS_PER_AXIS = 8192  # guards against voxelising metre-scale clouds at 1 voxel per unit
MAX_HOLE_FRACTION = 0.5  # a cloud with more empty columns than this is mostly invented by hole filling
FORCE_HINT = "pass force=True (command line: --force) to use it anyway"


class MapFormatError(ValueError):
    """A map file could not be read as a height map; the message names the file."""

    def __init__(self, source: str | Path, problem: str) -> None:
        super().__init__(f"{source}: {problem}")
        self.source = str(source)
        self.problem = problem


# ---------------------------------------------------------------------------
# Checks and hole filling
# ---------------------------------------------------------------------------


def check_height_map(heights: np.ndarray, source: str | Path = "<array>") -> np.ndarray:
    """Validate one filled map: 2D, at least 2 x 2, finite, not flat. Returns float64 (H, W)."""
    heights = np.asarray(heights)
    if heights.ndim != 2:
        raise MapFormatError(source, f"expected a 2D height map, got an array of shape {heights.shape}")
    if min(heights.shape) < 2:
        raise MapFormatError(source, f"a height map needs at least 2 x 2 cells, got shape {heights.shape}")
    if not (np.issubdtype(heights.dtype, np.integer) or np.issubdtype(heights.dtype, np.floating)):
        raise MapFormatError(source, f"heights must be integers or floats, got dtype {heights.dtype}")
    heights = heights.astype(np.float64)
    bad = ~np.isfinite(heights)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise MapFormatError(source, f"{int(bad.sum())} non-finite height(s) (NaN or inf), first at cell ({i}, {j})")
    if heights.min() == heights.max():
        raise MapFormatError(source, f"all heights are equal ({heights.min():g}): a flat map has no relief")
    return heights


def fill_holes(heights: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill cells where `valid` is False with the value of the nearest valid cell.

    Args:
      heights: (H, W) numbers; values at invalid cells are ignored.
      valid: (H, W) bool, True where `heights` holds data. At least one must be True.
    Returns:
      (H, W) float64 with every cell set. Distance is Euclidean in cells; among
      equally near valid cells the first in row-major order wins.
    """
    heights = np.asarray(heights, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if heights.shape != valid.shape or heights.ndim != 2:
        raise ValueError(f"fill_holes needs matching 2D arrays, got {heights.shape} and {valid.shape}")
    if not valid.any():
        raise ValueError("fill_holes: the map has no valid cell to fill from")
    filled = heights.copy()
    if valid.all():
        return filled
    # The nearest valid cell of any hole is a valid cell with a hole among its
    # 4 neighbours (a step towards the hole would otherwise be nearer), so only
    # those border cells are candidates.
    hole = ~valid
    padded = np.pad(hole, 1, constant_values=False)
    touches_hole = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
    candidates = np.argwhere(valid & touches_hole)  # row-major order
    holes = np.argwhere(hole)
    for start in range(0, len(holes), 2048):
        chunk = holes[start : start + 2048]
        sq_dist = ((chunk[:, None, :] - candidates[None, :, :]) ** 2).sum(-1)
        nearest = candidates[np.argmin(sq_dist, axis=1)]
        filled[chunk[:, 0], chunk[:, 1]] = heights[nearest[:, 0], nearest[:, 1]]
    return filled


# ---------------------------------------------------------------------------
# Point clouds
# ---------------------------------------------------------------------------


def read_xyz_points(path: str | Path, header: bool = True) -> np.ndarray:
    """Parse an `.xyz` text file into an (n, 3) float64 array of points.

    The first line is the header and is skipped when `header` is True (the
    reference format; the shipped maps were made the same way, even though in
    the paper's files that line holds a point). Blank lines are ignored; every
    other line must hold exactly three finite numbers.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError as error:
        raise MapFormatError(path, f"not a text point cloud ({error.reason})") from None
    lines = text.splitlines()
    first_data_line = 1 if header else 0
    points = []
    for number, line in enumerate(lines[first_data_line:], start=first_data_line + 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3:
            raise MapFormatError(path, f"line {number}: expected 3 numbers 'x y z', got {len(fields)} field(s): {line.strip()[:60]!r}")
        try:
            point = [float(field) for field in fields]
        except ValueError:
            raise MapFormatError(path, f"line {number}: not numbers: {line.strip()[:60]!r}") from None
        if not all(math.isfinite(v) for v in point):
            raise MapFormatError(path, f"line {number}: non-finite coordinate (NaN or inf): {line.strip()[:60]!r}")
        points.append(point)
    if not points:
        what = "empty file" if not text.strip() else "no points after the header line"
        raise MapFormatError(path, what)
    return np.asarray(points, dtype=np.float64)


def _voxel_indices(values: np.ndarray, n_voxels: int) -> np.ndarray:
    """Index of the nearest of `n_voxels` centres spread evenly from values.min() to values.max()."""
    low, extent = values.min(), values.max() - values.min()
    if n_voxels == 1 or extent == 0:
        return np.zeros(values.shape, dtype=np.int64)
    pitch = extent / (n_voxels - 1)
    return np.clip(np.floor((values - low) / pitch + 0.5), 0, n_voxels - 1).astype(np.int64)


def points_to_heights(
    points: np.ndarray,
    voxels: tuple[int, int, int] | None = None,
    source: str | Path = "<points>",
    force: bool = False,
) -> np.ndarray:
    """Voxelise an (n, 3) point cloud by its bounding box and extract the surface.

    Args:
      points: (n, 3) float x, y, z coordinates.
      voxels: (n_x, n_y, n_z) voxel counts. Default: one voxel per unit of
        extent plus one on each axis, i.e. the identity for integer clouds.
      source: name used in error messages.
      force: accept a cloud whose columns are more than half empty.
    Returns:
      (n_x, n_y) float64 surface height in voxels (0 = lowest voxel), holes filled.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MapFormatError(source, f"expected (n, 3) points, got shape {points.shape}")
    lows, highs = points.min(axis=0), points.max(axis=0)
    extent = highs - lows
    if len(points) == 1 or (extent[0] == 0 and extent[1] == 0):
        raise MapFormatError(source, "the cloud has a single (x, y) location; a height map needs an area")
    for axis, name in ((0, "x"), (1, "y")):
        if extent[axis] == 0:
            raise MapFormatError(source, f"every point has the same {name} = {lows[axis]:g}: not a 2D map")
    if extent[2] == 0:
        raise MapFormatError(source, f"all heights are equal (z = {lows[2]:g}): a flat map has no relief")
    if voxels is None:
        voxels = tuple(int(math.floor(e)) + 1 for e in extent)
        if max(voxels) > MAX_VOXELS_PER_AXIS:
            raise MapFormatError(
                source,
                f"the bounding box spans {tuple(float(e) for e in extent)} units, which at one voxel per unit is "
                f"{voxels} voxels; pass voxels=(n_x, n_y, n_z) to choose the resolution",
            )
    n_x, n_y, n_z = (int(v) for v in voxels)
    if min(n_x, n_y) < 2 or n_z < 2:
        raise MapFormatError(source, f"voxels must be at least (2, 2, 2), got {voxels}")
    ix = _voxel_indices(points[:, 0], n_x)
    iy = _voxel_indices(points[:, 1], n_y)
    iz = _voxel_indices(points[:, 2], n_z)

    column_min = np.full((n_x, n_y), np.iinfo(np.int64).max)
    column_max = np.full((n_x, n_y), -1)
    np.minimum.at(column_min, (ix, iy), iz)
    np.maximum.at(column_max, (ix, iy), iz)
    occupied = column_max >= 0
    holes = 1.0 - occupied.mean()
    if holes > MAX_HOLE_FRACTION and not force:
        raise MapFormatError(
            source,
            f"{len(points)} point(s) leave {holes:.0%} of the {n_x} x {n_y} columns empty, so the map would be mostly "
            f"hole filling; pass coarser voxels=(n_x, n_y, n_z) (command line: --voxels), or {FORCE_HINT}",
        )
    floors = column_min[occupied]
    solid_from_common_floor = floors.min() == floors.max()
    surface = np.where(occupied, column_max if solid_from_common_floor else column_min, 0).astype(np.float64)
    heights = fill_holes(surface, occupied)
    return check_height_map(heights, source)


def load_xyz(path: str | Path, voxels: tuple[int, int, int] | None = None, header: bool = True,
             force: bool = False) -> np.ndarray:
    """Load an `.xyz` point cloud as an (n_x, n_y) float64 height map in voxels (see module doc)."""
    return points_to_heights(read_xyz_points(path, header=header), voxels=voxels, source=path, force=force)


# ---------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------


def load_image(path: str | Path) -> np.ndarray:
    """Load a grayscale heat-map image as (rows, cols) float64 heights (intensity = height).

    Accepts 8/16/32-bit and float grayscale, grayscale with alpha (alpha is
    ignored), and RGB(A)/palette images whose red, green and blue are equal in
    every pixel. Raises `MapFormatError` for a colour image.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            if mode in ("1", "L", "I", "F") or mode.startswith("I;16"):
                heights = np.asarray(image)
            elif mode in ("LA", "La"):
                heights = np.asarray(image)[..., 0]
            else:
                rgb = np.asarray(image.convert("RGB"))
                if not (np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2])):
                    raise MapFormatError(
                        path,
                        f"a colour image (mode {mode}) with distinct red, green and blue channels is not a "
                        "height map; save the heat map as grayscale (intensity = height)",
                    )
                heights = rgb[..., 0]
    except UnidentifiedImageError:
        raise MapFormatError(path, "not an image Pillow can read") from None
    except OSError as error:
        raise MapFormatError(path, f"cannot read image: {error}") from None
    return check_height_map(heights.astype(np.float64), path)


# ---------------------------------------------------------------------------
# Arrays
# ---------------------------------------------------------------------------


def _fill_and_check(array: np.ndarray, missing: float | None, source: str) -> np.ndarray:
    """Fill `missing` cells of one 2D map and validate it."""
    if array.ndim != 2:
        raise MapFormatError(source, f"expected a 2D height map, got shape {array.shape}")
    if missing is not None:
        valid = array != missing
        if not valid.any():
            raise MapFormatError(source, f"every cell is the missing value {missing:g}")
        array = fill_holes(array, valid)
    return check_height_map(array, source)


def load_array(path: str | Path, missing: float | None = None, force: bool = False) -> np.ndarray:
    """Load a `.npy` or `.npz` map: (H, W) or a stack (N, H, W), float64, holes filled.

    Args:
      path: the file. In an `.npz`, the key `height` is used, else its single array.
      missing: value that marks a hole; default None, or the `.npz`'s scalar `missing` entry.
      force: read an (H, W, 3) or (H, W, 4) array as H maps of W x 3 (or 4) cells.
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                keys = list(archive.files)
                if "height" in keys:
                    array = archive["height"]
                elif len([k for k in keys if k != "missing"]) == 1:
                    array = archive[[k for k in keys if k != "missing"][0]]
                else:
                    raise MapFormatError(path, f"no 'height' array and not a single array; keys are {keys}")
                if missing is None and "missing" in keys:
                    missing = archive["missing"].item()
        else:
            array = np.load(path, allow_pickle=False)
    except MapFormatError:
        raise
    except (OSError, ValueError, EOFError) as error:
        raise MapFormatError(path, f"cannot read array file: {error}") from None
    if array.ndim == 2:
        return _fill_and_check(array, missing, str(path))
    if array.ndim == 3:
        if array.shape[0] == 0:
            raise MapFormatError(path, "the stack holds no maps (shape (0, ...))")
        if array.shape[2] in (3, 4) and min(array.shape[:2]) > array.shape[2] and not force:
            raise MapFormatError(
                path,
                f"an array of shape {array.shape} looks like a colour image (H x W pixels, {array.shape[2]} channels), "
                f"not a stack (N, H, W) of {array.shape[0]} maps of {array.shape[1]} x {array.shape[2]}; store one 2D "
                f"height map, or {FORCE_HINT}",
            )
        return np.stack([_fill_and_check(m, missing, f"{path}[{n}]") for n, m in enumerate(array)])
    raise MapFormatError(path, f"expected a 2D map or a 3D stack (N, H, W), got an array of shape {array.shape}")


# ---------------------------------------------------------------------------
# Dispatch
# ---------------------------------------------------------------------------


def load_heights(
    path: str | Path,
    *,
    voxels: tuple[int, int, int] | None = None,
    missing: float | None = None,
    force: bool = False,
) -> np.ndarray:
    """Load one map file by suffix: (H, W) float64, or (N, H, W) for an array stack.

    Args:
      path: an `.xyz`, `.npy`, `.npz` or image file.
      voxels: (n_x, n_y, n_z) for point clouds (see `points_to_heights`).
      missing: hole marker for arrays (see `load_array`).
      force: accept degenerate input (see the module docstring).
    """
    path = Path(path)
    if not path.is_file():
        raise MapFormatError(path, "no such file")
    if path.stat().st_size == 0:
        raise MapFormatError(path, "empty file")
    suffix = path.suffix.lower()
    if suffix in POINT_CLOUD_SUFFIXES:
        return load_xyz(path, voxels=voxels, force=force)
    if suffix in ARRAY_SUFFIXES:
        return load_array(path, missing=missing, force=force)
    if suffix in IMAGE_SUFFIXES:
        return load_image(path)
    raise MapFormatError(path, f"unknown map format {suffix!r}; supported: {', '.join(SUPPORTED_SUFFIXES)}")


def map_files(path: str | Path) -> list[Path]:
    """The map files at `path`: itself if a file, else the folder's supported files in sorted name order."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise MapFormatError(path, "no such file or folder")
    files = sorted(
        (p for p in path.iterdir() if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in SUPPORTED_SUFFIXES),
        key=lambda p: p.name,
    )
    if not files:
        raise MapFormatError(path, f"the folder holds no map files ({', '.join(SUPPORTED_SUFFIXES)})")
    return files


def load_maps(path: str | Path, **kwargs) -> list[tuple[str, np.ndarray]]:
    """Every map in a file or folder as (name, (H, W) float64) pairs, folder files in sorted order.

    A stack file contributes one entry per map, named "file[n]". `kwargs` go to `load_heights`.
    """
    maps = []
    for file in map_files(path):
        heights = load_heights(file, **kwargs)
        if heights.ndim == 2:
            maps.append((file.name, heights))
        else:
            maps.extend((f"{file.name}[{n}]", h) for n, h in enumerate(heights))
    return maps
