"""Figure 5 of the paper: simulator speed against the map size and the number of rays.

    python -m experiments.bench_speed [--sizes 16 24 32 48 64] [--rays 3 5 9 15 25] [--batch 1024]
                                      [--steps 100] [--numpy-steps 50] [--devices 2] [--out DIR] [--quick]

The paper (section 2, "Speed of the simulator") times its simulator with random
actions, u = 3 marching steps per voxel and a ray length (sensor range) of 11,
and reports about 100 steps/s at its slowest (Intel Core i7-8565U).

Settings. Each point is the large preset (section 5.2: Z = 24 height levels,
L = 3 rays per beam, 8 planar actions) with `grid_shape = (S, S, 24)` for a map
size S and `n_beams = K` for a ray count K. The "rays" swept are the beam count
K (`EnvParams.n_beams`, odd); each beam casts L = len(`ray_accuracy`) rays, so
the sensor casts K * L rays (the table shows both). u is
`EnvParams.samples_per_voxel` and the range is `EnvParams.sensor_range`; both
are pinned to the paper's 3 and 11 (the presets' values). `litter_count` keeps
the preset's density (63 per 32 x 32 cells). Maps: 8 random height maps
(uniform heights in `params.height_range`) per size.

Measured per (S, K), all in one process so that the three see the same load:

* jax b1: env-steps/s of one env, a jitted `lax.scan` of random actions that
  builds and consumes the observation every step (`experiments.bench_env.bench_jax`,
  mode state+obs); no Python runs between steps;
* jax bB: total env-steps/s of B envs stepped together (`--batch`), sharded over
  the CPU devices (one per core);
* numpy: the NumPy reference step (`mapping_jax.reference.reference_step`), one
  env, random actions, a Python loop (`experiments.bench_env.bench_numpy`);

and the ratios jax / numpy. Compilation is not timed. It prints a table;
`--out DIR` also writes speed.csv, speed.json (settings and rows) and
figure5.png (steps/s against S, one line per K, one panel per simulator, log
y, the paper's slowest ~100 steps/s as a horizontal line). `--quick` (2 small
sizes, 1 beam, a few steps, batch 16) is a smoke test: 4 rollouts compiled. The default sweep compiles
50 rollouts and takes several minutes on two cores.
"""

from __future__ import annotations

if __name__ == "__main__":  # before JAX starts: one XLA CPU device per core
    from mapping_jax.parallel import cpu_devices_flag

    cpu_devices_flag()

import argparse  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments.bench_env import bench_jax, bench_numpy  # noqa: E402
from mapping_jax.cli import exit_with_error  # noqa: E402
from mapping_jax.maps import MapBank  # noqa: E402
from mapping_jax.parallel import env_mesh  # noqa: E402
from mapping_jax.types import MAX_GRID_SIZE, EnvParams  # noqa: E402

PAPER_U = 3  # samples_per_voxel
PAPER_RANGE = 11  # sensor_range
PAPER_SLOWEST = 100.0  # steps/s, the paper's slowest point of Figure 5
FULL = dict(sizes=[16, 24, 32, 48, 64], rays=[3, 5, 9, 15, 25], batch=1024, steps=100, numpy_steps=50)
QUICK = dict(sizes=[8, 12], rays=[1], batch=16, steps=20, numpy_steps=10)
COLUMNS = ("size", "beams", "rays", "jax_batch1", "jax_batchB", "numpy", "ratio_batch1", "ratio_batchB")


def sweep_params(size: int, beams: int) -> EnvParams:
    """The large preset on an S x S map with K beams, u = 3 and range 11."""
    base = EnvParams.large()
    litter = max(1, round(base.litter_count * size * size / (base.grid_shape[0] * base.grid_shape[1])))
    return dataclasses.replace(base, grid_shape=(size, size, base.grid_shape[2]), n_beams=beams,
                               samples_per_voxel=PAPER_U, sensor_range=PAPER_RANGE, litter_count=litter)


def random_maps(params: EnvParams, n: int = 8, seed: int = 0) -> MapBank:
    """n maps of independent uniform heights in the params' height range."""
    lo, hi = params.height_range
    size_x, size_y, _ = params.grid_shape
    heights = np.random.default_rng(seed).integers(lo, hi + 1, size=(n, size_x, size_y))
    return MapBank(jnp.asarray(heights, jnp.int32))


def measure(size: int, beams: int, batch: int, steps: int, numpy_steps: int, mesh) -> dict:
    """One row of the table: steps/s of JAX at batch 1 and `batch`, of NumPy, and the ratios."""
    params = sweep_params(size, beams)
    maps = random_maps(params)
    jax_1 = bench_jax(params, maps, 1, steps, True, mesh)
    jax_b = bench_jax(params, maps, batch, steps, True, mesh)
    numpy = bench_numpy(params, maps, numpy_steps)
    return dict(size=size, beams=beams, rays=params.n_rays, jax_batch1=jax_1, jax_batchB=jax_b, numpy=numpy,
                ratio_batch1=jax_1 / numpy, ratio_batchB=jax_b / numpy)


def table_header(batch: int) -> str:
    b = f"b{batch}"
    return (f"{'size':>4} {'beams':>5} {'rays':>4} {'jax b1/s':>12} {f'jax {b}/s':>14} {'numpy/s':>10} "
            f"{'b1/np':>8} {f'{b}/np':>9}")


def table_row(row: dict) -> str:
    return (f"{row['size']:>4} {row['beams']:>5} {row['rays']:>4} {row['jax_batch1']:>12,.0f} "
            f"{row['jax_batchB']:>14,.0f} {row['numpy']:>10,.1f} {row['ratio_batch1']:>8,.1f} "
            f"{row['ratio_batchB']:>9,.1f}")


def write_tables(rows: list[dict], settings: dict, out: Path) -> None:
    with open(out / "speed.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    (out / "speed.json").write_text(json.dumps({"settings": settings, "rows": rows}, indent=1) + "\n")


def plot_speed(rows: list[dict], batch: int, path: Path) -> Path:
    """Figure 5: steps/s against map size, one line per beam count, a panel per simulator, log y."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("jax_batch1", "JAX, batch 1"), ("jax_batchB", f"JAX, batch {batch} (all envs)"),
              ("numpy", "NumPy reference")]
    beams = sorted({row["beams"] for row in rows})
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, len(beams)))
    fig, axes = plt.subplots(1, len(panels), figsize=(13.5, 4.2), sharey=True)
    for ax, (key, title) in zip(axes, panels):
        for k, colour in zip(beams, colours):
            points = sorted((row["size"], row[key], row["rays"]) for row in rows if row["beams"] == k)
            sizes, speeds, rays = zip(*points)
            ax.plot(sizes, speeds, "o-", color=colour, lw=1.5, ms=4, label=f"K = {k} beams ({rays[0]} rays)")
        ax.axhline(PAPER_SLOWEST, color="0.3", ls="--", lw=1.0, label=f"paper's slowest (~{PAPER_SLOWEST:.0f} steps/s)")
        ax.set_yscale("log")
        ax.set_xticks(sorted({row["size"] for row in rows}))
        ax.set_title(title)
        ax.set_xlabel("map size (cells a side)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("env steps / s")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Simulator speed, random actions, u = {PAPER_U}, sensor range {PAPER_RANGE}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=int, help=f"map sizes S, cells a side (default {FULL['sizes']})")
    parser.add_argument("--rays", nargs="+", type=int, help=f"beam counts K, odd (default {FULL['rays']})")
    parser.add_argument("--batch", type=int, help=f"the large batch B (default {FULL['batch']})")
    parser.add_argument("--steps", type=int, help=f"scan length of each timed JAX rollout (default {FULL['steps']})")
    parser.add_argument("--numpy-steps", type=int, help=f"steps of the NumPy reference (default {FULL['numpy_steps']})")
    parser.add_argument("--devices", type=int, default=None, help="devices to shard the batch over (default: all)")
    parser.add_argument("--out", type=Path, default=None, help="write speed.csv, speed.json and figure5.png here")
    parser.add_argument("--quick", action="store_true", help=f"smoke test: defaults {QUICK}")
    args = parser.parse_args(argv)
    for name, value in (QUICK if args.quick else FULL).items():  # flags given explicitly win
        if getattr(args, name) is None:
            setattr(args, name, value)
    check_args(args)
    return args


def check_args(args: argparse.Namespace) -> None:
    """Exit with one clear `error:` line for a value the sweep cannot use."""
    bad_sizes = [s for s in args.sizes if not 2 <= s <= MAX_GRID_SIZE]
    if bad_sizes:
        exit_with_error(f"--sizes must be map sizes in 2..{MAX_GRID_SIZE}, got {' '.join(map(str, bad_sizes))}")
    bad_rays = [k for k in args.rays if k < 1 or k % 2 == 0]
    if bad_rays:
        exit_with_error(f"--rays must be odd beam counts >= 1 (EnvParams.n_beams), got {' '.join(map(str, bad_rays))}")
    for flag in ("batch", "steps", "numpy_steps"):
        if getattr(args, flag) < 1:
            exit_with_error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    if args.devices is not None and not 1 <= args.devices <= jax.local_device_count():
        exit_with_error(f"--devices must be in 1..{jax.local_device_count()}, got {args.devices}")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        exit_with_error(f"--out {args.out}: exists and is not a folder")
    args.sizes, args.rays = sorted(set(args.sizes)), sorted(set(args.rays))


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    mesh = env_mesh(args.devices)
    settings = dict(samples_per_voxel=PAPER_U, sensor_range=PAPER_RANGE, rays_per_beam=EnvParams.large().rays_per_beam,
                    height_levels=EnvParams.large().grid_shape[2], batch=args.batch, steps=args.steps,
                    numpy_steps=args.numpy_steps, devices=mesh.size, platform=jax.devices()[0].platform,
                    paper_slowest=PAPER_SLOWEST)
    print(f"devices: {mesh.size} x {settings['platform']}; u = {PAPER_U}, range {PAPER_RANGE}, "
          f"{settings['rays_per_beam']} rays per beam, {settings['height_levels']} levels, random actions")
    print(table_header(args.batch))
    print("-" * len(table_header(args.batch)), flush=True)
    rows = []
    for size in args.sizes:
        for beams in args.rays:
            rows.append(measure(size, beams, args.batch, args.steps, args.numpy_steps, mesh))
            print(table_row(rows[-1]), flush=True)
    slowest = min(rows, key=lambda row: row["numpy"])
    print(f"slowest NumPy point: {slowest['numpy']:,.1f} steps/s (S = {slowest['size']}, K = {slowest['beams']}); "
          f"paper's slowest: ~{PAPER_SLOWEST:.0f} steps/s (i7-8565U)")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_tables(rows, settings, args.out)
        plot_speed(rows, args.batch, args.out / "figure5.png")
        print(f"wrote {args.out / 'speed.csv'}, {args.out / 'speed.json'}, {args.out / 'figure5.png'}")
    return rows


if __name__ == "__main__":
    main()
