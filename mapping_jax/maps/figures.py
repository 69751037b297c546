"""A side-by-side sheet of height maps: one row per source (real, learned, procedural, ...)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def comparison_sheet(rows: list[tuple[str, np.ndarray]], levels: tuple[int, int], path: str | Path,
                     title: str | None = None, dpi: int = 80) -> None:
    """Draw rows of maps to a PNG.

    rows: (label, heights (N, X, Y)) per row; every row shows its N maps (the
    longest row sets the number of columns). levels: (lo, hi) colour range.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("comparison_sheet needs at least one row")
    columns = max(len(heights) for _, heights in rows)
    figure, axes = plt.subplots(len(rows), columns, figsize=(1.2 * columns + 0.8, 1.35 * len(rows) + 0.3),
                                squeeze=False, layout="constrained")
    for r, (label, heights) in enumerate(rows):
        for c in range(columns):
            axis = axes[r, c]
            axis.set_xticks([])
            axis.set_yticks([])
            if c < len(heights):
                image = axis.imshow(np.asarray(heights[c]).T, origin="lower", cmap="terrain", vmin=levels[0],
                                    vmax=levels[1], interpolation="nearest")
            else:
                axis.axis("off")
        axes[r, 0].set_ylabel(label, fontsize=8)
    figure.colorbar(image, ax=axes, shrink=0.8, label="height; low = valley")
    if title:
        figure.suptitle(title, fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=dpi)
    plt.close(figure)
