"""Rebuild `seafloor_train.npz` (the shipped real maps) from the source archive.

    python mapping_jax/maps/data/build_seafloor_train.py SOURCE.npz [OUT.npz]

SOURCE.npz holds `height` uint8 [110, 120, 121] (surface height of each
column of the paper's point clouds N.xyz at their integer coordinates, 255 =
no data), `ids` [110] (N) and `missing` (255); see the module docstring of
`mapping_jax.maps.bank` for where the clouds come from. This script, run once
by the maintainers, writes:

* `height` uint8 [110, 119, 120]: row x = 0 and column y = 0 dropped (the
  clouds' coordinates start at 1, so they are always empty); inside each map's
  box the holes are filled with the nearest valid cell; outside it, 0.
* `box` int32 [110, 4]: (x0, x1, y0, y1), the half-open bounding box of each
  map's data in `height`. Most maps fill the whole 119 x 120 frame; maps 2, 3
  and 4 cover only about 98 x 99 cells of it. Loading crops
  to the box, so the empty frame is never stretched into fake terrain.
  For the two maps that are solid from a common floor (2 and 3) the box also
  leaves out the one-cell rim on two edges where that floor shows (height =
  the map minimum, walls of the solid rather than terrain).
* `ids` int32 [110]: source file number N.
* `duplicate_of` int32 [110]: -1, or the id of an earlier map matching this
  one in more than 90% of its cells (43 = 42, 54 = 53, 93 ~ 15).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mapping_jax.maps.loaders import fill_holes


def floor_rim_trimmed(valid: np.ndarray, heights: np.ndarray, box: list[int]) -> list[int]:
    """Shrink `box` past edge rows/columns whose valid cells all sit at the map's minimum."""
    floor = heights[valid].min()
    x0, x1, y0, y1 = box
    changed = True
    while changed:
        changed = False
        edges = {
            "x0": (heights[x0, y0:y1], valid[x0, y0:y1]),
            "x1": (heights[x1 - 1, y0:y1], valid[x1 - 1, y0:y1]),
            "y0": (heights[x0:x1, y0], valid[x0:x1, y0]),
            "y1": (heights[x0:x1, y1 - 1], valid[x0:x1, y1 - 1]),
        }
        for name, (line, ok) in edges.items():
            if ok.sum() > 0.9 * ok.size and np.all(line[ok] == floor):
                x0, x1, y0, y1 = (x0 + (name == "x0"), x1 - (name == "x1"), y0 + (name == "y0"), y1 - (name == "y1"))
                changed = True
                break
    return [x0, x1, y0, y1]


def build(source: Path, output: Path) -> None:
    archive = np.load(source)
    missing = int(archive["missing"])
    raw, ids = archive["height"], archive["ids"].astype(np.int32)
    if not (np.all(raw[:, 0, :] == missing) and np.all(raw[:, :, 0] == missing)):
        raise ValueError("expected row x = 0 and column y = 0 to be empty in every map")
    raw = raw[:, 1:, 1:]
    heights = np.zeros(raw.shape, np.uint8)
    boxes = np.zeros((len(raw), 4), np.int32)
    for n, h in enumerate(raw):
        valid = h != missing
        xs, ys = np.nonzero(valid.any(axis=1))[0], np.nonzero(valid.any(axis=0))[0]
        box = [xs.min(), xs.max() + 1, ys.min(), ys.max() + 1]
        surface = h.astype(np.int64)
        # Rims of floor-level cells only occur where the floor is constant (solid maps 2 and 3).
        if ids[n] in (2, 3):
            box = floor_rim_trimmed(valid, surface, box)
        x0, x1, y0, y1 = box
        heights[n, x0:x1, y0:y1] = fill_holes(surface[x0:x1, y0:y1], valid[x0:x1, y0:y1]).astype(np.uint8)
        boxes[n] = box
    duplicate_of = np.full(len(raw), -1, np.int32)
    for j in range(len(raw)):
        for i in range(j):
            if duplicate_of[j] < 0 and np.mean(archive["height"][i] == archive["height"][j]) > 0.9:
                duplicate_of[j] = ids[i]
    np.savez_compressed(output, height=heights, box=boxes, ids=ids, duplicate_of=duplicate_of)
    print(f"wrote {output}: {len(raw)} maps, boxes differing from the frame: "
          f"{[(int(i), b.tolist()) for i, b in zip(ids, boxes) if b.tolist() != [0, 119, 0, 120]]}, "
          f"duplicates: {[(int(i), int(d)) for i, d in zip(ids, duplicate_of) if d >= 0]}")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit(__doc__)
    build(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) == 3 else Path(__file__).with_name("seafloor_train.npz"))
