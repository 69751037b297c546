"""Map sources side by side: sampling speed, and quality against the 40 held-out real maps.

    python -m experiments.bench_generator                       # speed + quality + baseline scores
    python -m experiments.bench_generator --skip-scores --figure maps_compare.png

Speed: maps/s of a jitted, vmapped `sample` (one XLA CPU device) for the learned
generator, the procedural `TerrainGenerator` and the real-map bank.

Quality (`mapping_jax.maps.quality`), against the held-out real maps (large
preset grid, orientation 0): KS distance of each per-map statistic and the
total-variation distance of the pooled height histograms, for the real training
maps (the floor: two sets of real maps), `--count` learned maps and `--count`
procedural maps; the nearest-neighbour distance to the training maps (any of
their 8 orientations; a copy scores 0); and the lawn-mower and greedy
scores (`experiments.evaluate`, 400 steps) on 40 maps of each kind.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from mapping_jax.maps import LearnedGenerator, TerrainGenerator, materialise, shipped_split
from mapping_jax.maps import quality
from mapping_jax.types import EnvParams


def maps_per_second(source, n: int, repeats: int = 3) -> float:
    """Best-of-`repeats` throughput of jit(vmap(source.sample)) over n keys."""
    draw = jax.jit(jax.vmap(lambda k: source.sample(k).heights))
    keys = jax.random.split(jax.random.key(0), n)
    draw(keys).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        draw(keys).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return n / best


def speed_table(batch: int) -> None:
    print(f"\n## Sampling speed (maps/s, jit + vmap over {batch} keys, one CPU device)\n")
    print("| source | 32 x 32 (large) | 27 x 27 (small) |\n| --- | --- | --- |")
    rows = {"learned (GAN)": LearnedGenerator.from_params, "procedural": TerrainGenerator.from_params,
            "real bank": lambda p: shipped_split(p)[0]}
    for name, make in rows.items():
        rates = [maps_per_second(make(EnvParams.preset(p)), batch) for p in ("large", "small")]
        print(f"| {name} | {rates[0]:,.0f} | {rates[1]:,.0f} |", flush=True)


def quality_tables(count: int, seed: int, episodes: int, scores: bool) -> dict:
    params = EnvParams.large()
    levels = params.height_range
    train, validation = shipped_split(params)
    key_learned, key_procedural = jax.random.split(jax.random.key(seed))
    banks = {
        "real, training split": train,
        "learned (GAN)": materialise(LearnedGenerator.from_params(params), count, key_learned),
        "procedural": materialise(TerrainGenerator.from_params(params), count, key_procedural),
    }
    reference = np.asarray(validation.heights)
    samples = {name: np.asarray(bank.heights) for name, bank in banks.items()}
    table = quality.compare(samples, reference, levels)
    n_ref = len(reference)

    print(f"\n## Two-sample distances to the {n_ref} held-out real maps (KS statistic; histogram: total variation)\n")
    columns = list(quality.STATISTICS) + ["height_histogram"]
    print("| maps | N | " + " | ".join(columns) + " |\n|" + " --- |" * (len(columns) + 2))
    for name, row in table.items():
        print(f"| {name} | {len(samples[name])} | " + " | ".join(f"{row[c]:.2f}" for c in columns) + " |")
    print("\nKS critical value (5%) for these sizes: "
          + ", ".join(f"{name}: {1.36 * np.sqrt((len(s) + n_ref) / (len(s) * n_ref)):.2f}" for name, s in samples.items()))

    stats = {name: quality.map_statistics(m, levels) for name, m in {"held-out real": reference, **samples}.items()}
    print("\n## Per-map statistics (median [10%, 90%])\n")
    print("| maps | " + " | ".join(quality.STATISTICS) + " |\n|" + " --- |" * (len(quality.STATISTICS) + 1))
    for name, s in stats.items():
        cells = [f"{np.median(s[c]):.3f} [{np.quantile(s[c], 0.1):.3f}, {np.quantile(s[c], 0.9):.3f}]" for c in quality.STATISTICS]
        print(f"| {name} | " + " | ".join(cells) + " |")

    training = np.asarray(train.heights)
    nearest = {
        "held-out real": quality.nearest_distances(reference, training),
        "real, training split (other maps)": quality.nearest_distances(training, training, exclude_self=True),
        "learned (GAN)": quality.nearest_distances(samples["learned (GAN)"], training),
        "procedural": quality.nearest_distances(samples["procedural"], training),
    }
    floor = nearest["held-out real"].min()
    print("\n## Nearest training map (mean |height difference| in levels, over the 8 orientations; copy = 0)\n")
    print(f"| maps | min | median | share closer than the closest held-out map ({floor:.2f}) |\n| --- | --- | --- | --- |")
    for name, d in nearest.items():
        print(f"| {name} | {d.min():.2f} | {np.median(d):.2f} | {np.mean(d < floor):.0%} |")

    result = dict(distances=table, nearest={k: v.tolist() for k, v in nearest.items()})
    if scores:
        result["scores"] = score_table(params, {"held-out real": validation, **banks}, episodes)
    return result


def score_table(params: EnvParams, banks: dict, episodes: int) -> dict:
    from agents.policies import greedy_policy, lawn_mower
    from agents.evaluation import evaluate

    print(f"\n## Baseline scores on {episodes} maps of each kind (litter found of {params.litter_count}, mean ± std)\n")
    print("| maps | lawn mower after 50 | lawn mower at 400 | greedy after 50 | greedy at 400 |\n| --- | --- | --- | --- | --- |")
    out = {}
    for name, bank in banks.items():
        row = {}
        for policy_name, policy in (("lawn mower", lawn_mower(params)), ("greedy", greedy_policy())):
            found = evaluate(policy, params, bank.subset(np.arange(min(episodes, bank.size))), episodes=episodes).litter_found
            row[policy_name] = dict(after_50=found[:, 50].tolist(), end=found[:, -1].tolist())
        out[name] = row
        cells = [f"{np.mean(row[p][t]):.1f} ± {np.std(row[p][t]):.1f}" for p in ("lawn mower", "greedy") for t in ("after_50", "end")]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    return out


def figure(path: str, count: int, seed: int) -> None:
    from mapping_jax.maps.__main__ import build_parser, compare_sheet

    params = EnvParams.large()
    args = build_parser().parse_args(["preview", "compare", "-o", path, "--count", str(count), "--seed", str(seed), "--dpi", "70"])
    compare_sheet(params, params.height_range, args)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=4096, help="keys per timed call (default 4096)")
    parser.add_argument("--count", type=int, default=400, help="generated maps per source for the quality table")
    parser.add_argument("--episodes", type=int, default=40, help="episodes per map kind for the scores (default 40)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-scores", action="store_true")
    parser.add_argument("--figure", help="also write a real / learned / procedural sheet to this PNG")
    parser.add_argument("--json", help="write the distances, nearest distances and scores to this file")
    args = parser.parse_args(argv)
    if not args.skip_speed:
        speed_table(args.batch)
    result = quality_tables(args.count, args.seed, args.episodes, not args.skip_scores)
    if args.figure:
        figure(args.figure, 8, args.seed)
        print(f"\nwrote {args.figure}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle)


if __name__ == "__main__":
    main()
