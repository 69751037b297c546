"""How much generated maps look like real ones: per-map statistics, two-sample distances, copy check.

All functions take stacks of integer height maps (N, X, Y) in levels (lo, hi)
(NumPy, outside jit). Per-map statistics (`map_statistics`):

* `mean_height`: mean of (h - lo) / (hi - lo), in [0, 1] (the height histogram's centre);
* `height_spread`: standard deviation of the same;
* `slope`: mean |h[i+1, j] - h[i, j]| and |h[i, j+1] - h[i, j]|, levels per cell;
* `deep_fraction`: fraction of cells in the `deep_layers` deepest levels (where litter goes);
* `valley_size`: cells in the largest 8-connected region of those deepest levels,
  as a fraction of the map (how long and connected the valley/channel network is);
* `spectral_slope`: slope of log power vs log frequency of the radially averaged
  power spectrum (`radial_spectrum`) over radii 1 .. min(X, Y) / 2 (steeper = smoother).

`ks_distance` is the two-sample Kolmogorov-Smirnov statistic (0 = identical
distributions, 1 = disjoint) and `ks_pvalue` its asymptotic p-value;
`histogram_distance` is the total-variation distance of the pooled height
histograms. `nearest_distances` gives, per map, the mean absolute height
difference to the closest reference map in any of its 8 orientations (copies score 0).
"""

from __future__ import annotations

import math

import numpy as np

STATISTICS = ("mean_height", "height_spread", "slope", "deep_fraction", "valley_size", "spectral_slope")


def largest_component(mask: np.ndarray) -> int:
    """Cells in the largest 8-connected region of a 2D bool mask (0 if none)."""
    labels = np.full(mask.shape, -1)
    best = 0
    for seed in zip(*np.nonzero(mask)):
        if labels[seed] >= 0:
            continue
        labels[seed] = 1
        stack, size = [seed], 0
        while stack:
            i, j = stack.pop()
            size += 1
            for a in range(max(i - 1, 0), min(i + 2, mask.shape[0])):
                for b in range(max(j - 1, 0), min(j + 2, mask.shape[1])):
                    if mask[a, b] and labels[a, b] < 0:
                        labels[a, b] = 1
                        stack.append((a, b))
        best = max(best, size)
    return best


def radial_spectrum(heights: np.ndarray) -> np.ndarray:
    """(R,) mean power |FFT|^2 of the zero-mean map at integer radii 0 .. min(X, Y) // 2 (radius in cycles per map)."""
    heights = np.asarray(heights, np.float64)
    power = np.abs(np.fft.fft2(heights - heights.mean())) ** 2
    fx = np.fft.fftfreq(heights.shape[0]) * heights.shape[0]
    fy = np.fft.fftfreq(heights.shape[1]) * heights.shape[1]
    radius = np.rint(np.sqrt(fx[:, None] ** 2 + fy[None, :] ** 2)).astype(int)
    n_r = min(heights.shape) // 2 + 1
    inside = radius < n_r
    total = np.bincount(radius[inside], power[inside], minlength=n_r)
    count = np.bincount(radius[inside], minlength=n_r)
    return total / np.maximum(count, 1)


def map_statistics(maps: np.ndarray, levels: tuple[int, int], deep_layers: int = 3) -> dict[str, np.ndarray]:
    """Per-map statistics (module docstring) of (N, X, Y) maps: {name: (N,) float64}."""
    maps = np.asarray(maps)
    if maps.ndim != 3:
        raise ValueError(f"map_statistics expects maps of shape (N, X, Y), got {maps.shape}")
    lo, hi = levels
    unit = (maps - lo) / (hi - lo)
    slope = 0.5 * (np.abs(np.diff(maps, axis=1)).mean(axis=(1, 2)) + np.abs(np.diff(maps, axis=2)).mean(axis=(1, 2)))
    deep = maps < lo + deep_layers
    radii = np.arange(1, min(maps.shape[1:]) // 2 + 1)
    spectra = np.stack([radial_spectrum(h)[1:] for h in maps])
    spectral_slope = np.polyfit(np.log(radii), np.log(spectra + 1e-12).T, 1)[0]
    return {
        "mean_height": unit.mean(axis=(1, 2)),
        "height_spread": unit.std(axis=(1, 2)),
        "slope": slope,
        "deep_fraction": deep.mean(axis=(1, 2)),
        "valley_size": np.array([largest_component(m) for m in deep]) / math.prod(maps.shape[1:]),
        "spectral_slope": spectral_slope,
    }


def ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic: max |F_a(x) - F_b(x)| over x."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    if a.size == 0 or b.size == 0:
        raise ValueError("ks_distance needs two non-empty samples")
    points = np.concatenate([a, b])
    cdf_a = np.searchsorted(a, points, side="right") / a.size
    cdf_b = np.searchsorted(b, points, side="right") / b.size
    return float(np.max(np.abs(cdf_a - cdf_b)))


def ks_pvalue(distance: float, n: int, m: int) -> float:
    """Asymptotic p-value of a two-sample KS statistic for samples of sizes n and m (Kolmogorov series)."""
    effective = math.sqrt(n * m / (n + m))
    lam = (effective + 0.12 + 0.11 / effective) * distance
    if lam < 1e-3:
        return 1.0
    total = sum((-1) ** (k - 1) * math.exp(-2.0 * (k * lam) ** 2) for k in range(1, 101))
    return float(min(1.0, max(0.0, 2.0 * total)))


def histogram_distance(a: np.ndarray, b: np.ndarray, levels: tuple[int, int]) -> float:
    """Total-variation distance (0..1) of the pooled height histograms of two map stacks."""
    lo, hi = levels
    bins = np.arange(lo, hi + 2) - 0.5
    p = np.histogram(np.asarray(a), bins)[0].astype(np.float64)
    q = np.histogram(np.asarray(b), bins)[0].astype(np.float64)
    return float(0.5 * np.abs(p / p.sum() - q / q.sum()).sum())


def nearest_distances(maps: np.ndarray, reference: np.ndarray, exclude_self: bool = False) -> np.ndarray:
    """(N,) mean |h - h_ref| (levels) to the nearest of the reference maps in any of their 8 orientations.

    exclude_self: `maps` is `reference` itself; map i is not compared with reference map i.
    """
    maps, reference = np.asarray(maps, np.float32), np.asarray(reference, np.float32)
    if maps.shape[1:] != reference.shape[1:]:
        raise ValueError(f"maps {maps.shape[1:]} and reference {reference.shape[1:]} differ in shape")
    oriented = [np.rot90(reference, k % 4, axes=(1, 2)) for k in range(8)]
    oriented = [np.swapaxes(o, 1, 2) if k >= 4 else o for k, o in enumerate(oriented)]
    if len({o.shape for o in oriented}) > 1:
        oriented = [oriented[k] for k in (0, 2, 5, 7)]  # non-square maps: the shape-preserving transforms
    distances = np.stack([np.abs(maps[:, None] - o[None]).mean(axis=(2, 3)) for o in oriented]).min(axis=0)
    if exclude_self:
        distances[np.arange(len(maps)), np.arange(len(maps))] = np.inf
    return distances.min(axis=1)


def compare(samples: dict[str, np.ndarray], reference: np.ndarray, levels: tuple[int, int]) -> dict[str, dict[str, float]]:
    """KS distance of every statistic, and the histogram distance, of each sample set against `reference`.

    Returns {sample name: {statistic: KS distance, ..., "height_histogram": TV distance}}.
    """
    ref_stats = map_statistics(reference, levels)
    table = {}
    for name, maps in samples.items():
        stats = map_statistics(maps, levels)
        row = {s: ks_distance(stats[s], ref_stats[s]) for s in STATISTICS}
        row["height_histogram"] = histogram_distance(maps, reference, levels)
        table[name] = row
    return table
