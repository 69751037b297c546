"""Command line for map data: convert files to a simulator bank, preview maps.

    python -m mapping_jax.maps convert IN --shape X Y Z -o OUT.npz
    python -m mapping_jax.maps preview IN -o OUT.png

IN is a map file (.xyz, .npy, .npz, or an image), a folder of them (read in
sorted name order), `default` (the shipped real maps) or `generated` (maps
from the procedural `TerrainGenerator`).

`convert` writes an .npz with `height` (N, X, Y) (uint8, or uint16 for more
than 256 levels), `ids` (N,) int32, `names` (N,) str and `levels` (lo, hi);
`load_bank(OUT.npz, params)` reads it back unchanged when the levels agree.
`preview` draws a sheet of height maps (low = valley, dark) with litter
sampled as `reset` would (red dots), so you can check what the simulator sees.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from mapping_jax.cli import exit_with_error
from mapping_jax.types import EnvParams

SPECIAL_INPUTS = ("default", "generated")
ENV_DEFAULTS = EnvParams()


def plural(count: int, noun: str) -> str:
    """'1 map', '2 maps'."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _levels(args: argparse.Namespace, n_z: int) -> tuple[int, int]:
    """Height range from --levels, else from --altitude / --sensor-range like EnvParams.height_range."""
    if args.levels is not None:
        lo, hi = args.levels
    else:
        lo, hi = max(0, args.altitude - args.sensor_range), args.altitude - 1
    if not 0 <= lo < hi <= n_z - 1:
        raise ValueError(f"levels ({lo}, {hi}) must satisfy 0 <= lo < hi <= Z - 1 = {n_z - 1}; pass --levels LO HI")
    return lo, hi


def _generated(shape: tuple[int, int], levels: tuple[int, int], count: int, seed: int) -> np.ndarray:
    """(count, X, Y) int32 procedural maps from `seed`."""
    import jax

    from mapping_jax.maps.generator import TerrainGenerator

    generator = TerrainGenerator(shape=shape, levels=levels)
    keys = jax.random.split(jax.random.key(seed), count)
    return np.asarray(jax.jit(jax.vmap(generator.sample))(keys).heights)


def convert(args: argparse.Namespace) -> None:
    """Resize maps to X x Y, quantise them to integer levels and save them as one .npz bank."""
    from mapping_jax.maps.bank import shipped_maps
    from mapping_jax.maps.loaders import MapFormatError, load_maps
    from mapping_jax.maps.transform import prepare_map

    n_x, n_y, n_z = args.shape
    levels = _levels(args, n_z)
    if args.input == "generated":
        heights = _generated((n_x, n_y), levels, args.count, args.seed)
        names = [f"generated[{n}]" for n in range(len(heights))]
        ids = np.arange(len(heights))
    else:
        if args.input == "default":
            native, ids, _ = shipped_maps()
            raw = [(f"{i}.xyz", h) for i, h in zip(ids, native)]
        else:
            voxels = tuple(args.voxels) if args.voxels else None
            raw = load_maps(args.input, voxels=voxels, missing=args.missing, force=args.force)
            ids = np.arange(len(raw))
        prepared = []
        for name, h in raw:
            try:
                prepared.append(prepare_map(h, (n_x, n_y), levels, args.method))
            except ValueError as error:
                raise MapFormatError(name, f"cannot resize and quantise: {error}") from None
        heights = np.stack(prepared)
        names = [name for name, _ in raw]
    dtype = np.uint8 if levels[1] <= 255 else np.uint16
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        output,
        height=heights.astype(dtype),
        ids=np.asarray(ids, np.int32),
        names=np.asarray(names, dtype=str),
        levels=np.asarray(levels, np.int32),
    )
    print(f"wrote {plural(len(heights), 'map')} of {n_x} x {n_y} with heights {levels[0]}..{levels[1]} to {output}")


def preview(args: argparse.Namespace) -> None:
    """Draw a PNG sheet of maps as the simulator gets them, with sampled litter."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = EnvParams.preset(args.preset)
    if args.shape is not None:
        params = dataclasses.replace(params, grid_shape=tuple(args.shape))
    levels = tuple(args.levels) if args.levels is not None else params.height_range
    n_x, n_y, _ = params.grid_shape

    if args.input == "generated":
        heights = _generated((n_x, n_y), levels, args.count, args.seed)
        titles = [f"generated {n}" for n in range(len(heights))]
    else:
        from mapping_jax.maps.bank import default_bank, load_bank

        if args.input == "default":
            bank = default_bank(params, levels=levels)
            names = [f"id {int(i)}" for i in bank.ids]
        else:
            from mapping_jax.maps.loaders import map_files

            bank = load_bank(args.input, params, levels=levels, voxels=tuple(args.voxels) if args.voxels else None,
                             force=args.force)
            names = [p.name for p in map_files(args.input)]
            names = names if len(names) == bank.size else [f"#{n}" for n in range(bank.size)]  # stacks: one file, many maps
        shown = np.arange(min(args.count, bank.size))
        heights = np.asarray(bank.heights)[shown]
        titles = [f"map {int(i)} ({names[i]})" for i in shown]

    litter = None
    if not args.no_litter:
        try:
            from mapping_jax.litter import place_litter
        except ImportError as error:
            print(f"warning: litter not drawn ({error})", file=sys.stderr)
        else:
            keys = jax.random.split(jax.random.key(args.seed + 1), len(heights))
            litter = np.asarray(jax.vmap(lambda k, h: place_litter(k, h, params))(keys, jax.numpy.asarray(heights)))

    columns = min(len(heights), args.columns)
    rows = -(-len(heights) // columns)
    figure, axes = plt.subplots(
        rows, columns, figsize=(1.9 * columns + 1.0, 2.0 * rows + 0.5), squeeze=False, layout="constrained"
    )
    for axis in axes.flat:
        axis.axis("off")
    for n, (axis, h) in enumerate(zip(axes.flat, heights)):
        image = axis.imshow(h.T, origin="lower", cmap="terrain", vmin=levels[0], vmax=levels[1], interpolation="nearest")
        if litter is not None:
            xs, ys = np.nonzero(litter[n])
            axis.scatter(xs, ys, s=6, c="red", marker="o", linewidths=0)
        axis.set_title(titles[n], fontsize=8)
    figure.colorbar(image, ax=axes, shrink=min(1.0, 0.4 + 0.2 * rows), label="height (voxels); low = valley")
    litter_note = f", litter = red ({params.litter_count} per map)" if litter is not None else ""
    figure.suptitle(f"{args.input}: {n_x} x {n_y}, heights {levels[0]}..{levels[1]}{litter_note}", fontsize=10)
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(output, dpi=args.dpi)
    plt.close(figure)
    print(f"wrote a sheet of {plural(len(heights), 'map')} to {output}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m mapping_jax.maps",
        description="Convert seafloor data into simulator height maps, or preview them.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    input_help = "a map file (.xyz, .npy, .npz, image), a folder of them, 'default' (shipped real maps) or 'generated'"

    def add_common(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("input", metavar="IN", help=input_help)
        sub.add_argument("--levels", nargs=2, type=int, metavar=("LO", "HI"), help="integer height range of the output maps")
        sub.add_argument("--voxels", nargs=3, type=int, metavar=("NX", "NY", "NZ"),
                         help="voxel counts for .xyz clouds (default: one per unit of the bounding box)")
        sub.add_argument("--count", type=int, default=16, help="maps to generate / show (default 16)")
        sub.add_argument("--seed", type=int, default=0, help="seed for generated maps and litter (default 0)")
        sub.add_argument("--force", action="store_true",
                         help="accept degenerate input: clouds with mostly empty columns, (H, W, 3) arrays")

    to_npz = commands.add_parser("convert", help="resize and quantise maps into an .npz bank", description=convert.__doc__)
    add_common(to_npz)
    to_npz.add_argument("--shape", nargs=3, type=int, required=True, metavar=("X", "Y", "Z"), help="simulator grid in voxels")
    to_npz.add_argument("-o", "--output", required=True, metavar="OUT.npz", help="output file")
    to_npz.add_argument("--altitude", type=int, default=ENV_DEFAULTS.altitude,
                        help=f"flight altitude for the default levels (default {ENV_DEFAULTS.altitude})")
    to_npz.add_argument("--sensor-range", type=int, default=ENV_DEFAULTS.sensor_range,
                        help=f"sensor range for the default levels (default {ENV_DEFAULTS.sensor_range}): "
                        "levels = (altitude - range, altitude - 1)")
    to_npz.add_argument("--method", choices=("area", "bilinear"), default="area", help="resize filter (default area)")
    to_npz.add_argument("--missing", type=float, help="value marking holes in .npy/.npz input")
    to_npz.set_defaults(run=convert)

    sheet = commands.add_parser("preview", help="draw a PNG sheet of maps with litter", description=preview.__doc__)
    add_common(sheet)
    sheet.add_argument("-o", "--output", required=True, metavar="OUT.png", help="output image")
    sheet.add_argument("--preset", choices=("small", "large"), default="large", help="EnvParams preset (default large)")
    sheet.add_argument("--shape", nargs=3, type=int, metavar=("X", "Y", "Z"), help="override the preset's grid")
    sheet.add_argument("--columns", type=int, default=8, help="maps per row (default 8)")
    sheet.add_argument("--dpi", type=int, default=100)
    sheet.add_argument("--no-litter", action="store_true", help="draw heights only")
    sheet.set_defaults(run=preview)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.count < 1:
        exit_with_error("--count must be >= 1")
    try:
        args.run(args)
    except ValueError as error:  # includes MapFormatError: name the file and the problem, no traceback
        exit_with_error(error)
    return 0


if __name__ == "__main__":
    sys.exit(main())
