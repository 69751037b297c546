"""Command line for map data: convert files to a simulator bank, preview maps.

    python -m mapping_jax.maps convert IN --shape X Y Z -o OUT.npz
    python -m mapping_jax.maps preview IN -o OUT.png
    python -m mapping_jax.maps train-generator --out DIR [--steps N] [--resume]

IN is a map file (.xyz, .npy, .npz, or an image), a folder of them (read in
sorted name order), `default` (the shipped real maps), `generated` (maps
from the procedural `TerrainGenerator`) or `learned` (maps from the shipped
`LearnedGenerator`); `preview compare` draws held-out real maps, learned and
procedural maps side by side, one row each.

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

SPECIAL_INPUTS = ("default", "generated", "learned", "compare")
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


def _generated(shape: tuple[int, int], levels: tuple[int, int], count: int, seed: int, kind: str = "generated") -> np.ndarray:
    """(count, X, Y) int32 maps from `seed`: procedural (kind "generated") or from the learned generator ("learned")."""
    import jax

    from mapping_jax.maps.generator import TerrainGenerator
    from mapping_jax.maps.learned import LearnedGenerator

    if kind == "learned":
        generator = LearnedGenerator.load(None, shape=shape, levels=levels)
    else:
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
    if args.input == "compare":
        raise ValueError("'compare' is for preview only; convert 'default', 'generated' or 'learned'")
    if args.input in ("generated", "learned"):
        heights = _generated((n_x, n_y), levels, args.count, args.seed, args.input)
        names = [f"{args.input}[{n}]" for n in range(len(heights))]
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

    if args.input == "compare":
        compare_sheet(params, levels, args)
        return
    if args.input in ("generated", "learned"):
        heights = _generated((n_x, n_y), levels, args.count, args.seed, args.input)
        titles = [f"{args.input} {n}" for n in range(len(heights))]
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


def compare_sheet(params: EnvParams, levels: tuple[int, int], args: argparse.Namespace) -> None:
    """Held-out real maps, learned maps and procedural maps, one row each, `args.count` per row."""
    from mapping_jax.maps.bank import VALIDATION_MAPS, default_bank, split_bank
    from mapping_jax.maps.figures import comparison_sheet

    n_x, n_y, _ = params.grid_shape
    real = np.asarray(split_bank(default_bank(params, levels), VALIDATION_MAPS)[1].heights)[: args.count]
    learned = _generated((n_x, n_y), levels, args.count, args.seed, "learned")
    procedural = _generated((n_x, n_y), levels, args.count, args.seed, "generated")
    rows = [("real (held out)", real), ("learned (GAN)", learned), ("procedural", procedural)]
    comparison_sheet(rows, levels, args.output, title=f"{n_x} x {n_y}, heights {levels[0]}..{levels[1]}", dpi=args.dpi)
    print(f"wrote a sheet of real, learned and procedural maps to {args.output}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m mapping_jax.maps",
        description="Convert seafloor data into simulator height maps, or preview them.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    input_help = ("a map file (.xyz, .npy, .npz, image), a folder of them, 'default' (shipped real maps), "
                  "'generated' (procedural), 'learned' (the shipped GAN) or, for preview, 'compare'")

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

    from mapping_jax.maps.train_generator import GeneratorTrainConfig

    defaults = GeneratorTrainConfig()
    gan = commands.add_parser("train-generator", help="train the learned generator on the shipped training maps",
                              description=train_generator.__doc__)
    gan.add_argument("--out", required=True, metavar="DIR", help="run folder (checkpoints, previews, weights)")
    gan.add_argument("--steps", type=int, default=defaults.steps, help=f"training steps (default {defaults.steps})")
    gan.add_argument("--batch", type=int, default=defaults.batch, help=f"batch size (default {defaults.batch})")
    gan.add_argument("--seed", type=int, default=defaults.seed, help=f"seed (default {defaults.seed})")
    gan.add_argument("--tiny", action="store_true", help="a tiny network (smoke tests, not for use)")
    gan.add_argument("--checkpoint-every", type=int, default=250, help="steps between checkpoints (default 250)")
    gan.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    gan.add_argument("--no-progress", action="store_true", help="no progress bar")
    gan.set_defaults(run=train_generator, count=1)
    return parser


def train_generator(args: argparse.Namespace) -> None:
    """Train the GAN of `mapping_jax.maps.learned` on the 67 real training maps (never the 40 held out)."""
    from mapping_jax.maps.train_generator import FINAL_WEIGHTS, GeneratorTrainConfig, train

    tiny = dict(latent=8, g_widths=(8, 8, 4, 4), d_widths=(4, 4, 8, 8), crops=0) if args.tiny else {}
    config = GeneratorTrainConfig(steps=args.steps, batch=args.batch, seed=args.seed, **tiny)
    train(config, args.out, resume=args.resume, checkpoint_every=args.checkpoint_every, progress=not args.no_progress)
    print(f"wrote {Path(args.out) / FINAL_WEIGHTS}; copy it to mapping_jax/maps/data/ to ship it")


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
