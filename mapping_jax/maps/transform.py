"""Resize height maps to the simulator grid and quantise them to integer levels.

Both steps are plain NumPy and run once, when a bank is built (not inside jit).

* `resize(heights, (X, Y))` resamples a 2D float map with a separable linear
  filter: "area" (box average of the covered source cells; the default, right
  for shrinking a 120 x 121 map to 32 x 32) or "bilinear" (half-pixel centres,
  for enlarging). Both filters have non-negative weights that sum to one, so the
  output stays within the input's [min, max] and a higher input never gives a
  lower output (the filter is monotone: valleys stay valleys).
* `quantise(heights, (lo, hi))` maps the map's minimum to `lo`, its maximum to
  `hi`, linearly in between, and rounds half up to integers. It preserves the
  order of heights (ties allowed) and always hits both `lo` and `hi` exactly.
* `prepare_map` does both: what every loader's output goes through before the
  env sees it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

ResizeMethod = Literal["area", "bilinear"]


def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights: overlap of output cell i with input cell j, rows sum to 1.

    Output cell i covers [i, i + 1) * n_in / n_out in input-cell units.
    """
    scale = n_in / n_out
    out_lo = np.arange(n_out)[:, None] * scale
    out_hi = out_lo + scale
    in_lo = np.arange(n_in)[None, :].astype(np.float64)
    overlap = np.clip(np.minimum(out_hi, in_lo + 1.0) - np.maximum(out_lo, in_lo), 0.0, None)
    return overlap / overlap.sum(axis=1, keepdims=True)


def _bilinear_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) linear-interpolation weights with half-pixel centres, rows sum to 1."""
    scale = n_in / n_out
    source = np.clip((np.arange(n_out) + 0.5) * scale - 0.5, 0.0, n_in - 1.0)
    left = np.floor(source).astype(int)
    right = np.minimum(left + 1, n_in - 1)
    frac = source - left
    weights = np.zeros((n_out, n_in))
    np.add.at(weights, (np.arange(n_out), left), 1.0 - frac)
    np.add.at(weights, (np.arange(n_out), right), frac)
    return weights


def resize(heights: np.ndarray, shape: tuple[int, int], method: ResizeMethod = "area") -> np.ndarray:
    """Resample a 2D height map to `shape`.

    Args:
      heights: (H, W) real heights, any units.
      shape: (X, Y) output size in cells, both >= 1.
      method: "area" (box average, default) or "bilinear".
    Returns:
      (X, Y) float64 heights in the input's units, within [min, max] of the input.
      Same shape in and out returns the input values unchanged.
    """
    heights = np.asarray(heights, dtype=np.float64)
    if heights.ndim != 2:
        raise ValueError(f"resize expects a 2D height map, got shape {heights.shape}")
    n_x, n_y = (int(s) for s in shape)
    if n_x < 1 or n_y < 1:
        raise ValueError(f"resize target shape must be positive, got {shape}")
    if method == "area":
        make_weights = _area_weights
    elif method == "bilinear":
        make_weights = _bilinear_weights
    else:
        raise ValueError(f"unknown resize method {method!r}; choose 'area' or 'bilinear'")
    weights_x = make_weights(heights.shape[0], n_x)
    weights_y = make_weights(heights.shape[1], n_y)
    resized = weights_x @ heights @ weights_y.T
    # Rounding in the matrix products can step a hair outside the input range.
    return np.clip(resized, heights.min(), heights.max())


def quantise(heights: np.ndarray, levels: tuple[int, int]) -> np.ndarray:
    """Linearly rescale a map so its min -> lo and max -> hi, then round to integers.

    Args:
      heights: (..., X, Y) real heights; the min and max are taken over the whole array.
      levels: (lo, hi) integer heights, lo < hi (e.g. `EnvParams.height_range`).
    Returns:
      int32 array, same shape, values in lo..hi with both lo and hi present.
      Order-preserving: h1 < h2 implies q1 <= q2 (rounding can merge levels).
    Raises:
      ValueError: if the map is flat (min == max), has non-finite values, or lo >= hi.
    """
    lo, hi = (int(v) for v in levels)
    if lo >= hi:
        raise ValueError(f"quantise levels must satisfy lo < hi, got {levels}")
    heights = np.asarray(heights, dtype=np.float64)
    if not np.all(np.isfinite(heights)):
        raise ValueError("quantise got non-finite heights (NaN or inf)")
    h_min, h_max = heights.min(), heights.max()
    if h_min == h_max:
        raise ValueError(f"quantise got a flat map (every height is {h_min}); it has no relief to rescale")
    scaled = (heights - h_min) / (h_max - h_min) * (hi - lo)  # exactly 0 at min and hi - lo at max
    return (lo + np.floor(scaled + 0.5)).astype(np.int32)


def prepare_map(
    heights: np.ndarray,
    shape: tuple[int, int],
    levels: tuple[int, int],
    method: ResizeMethod = "area",
) -> np.ndarray:
    """Resize a raw (H, W) map to `shape` = (X, Y) and quantise it to `levels`: (X, Y) int32."""
    return quantise(resize(heights, shape, method), levels)
