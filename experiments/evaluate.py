"""The evaluation protocol of section 5: every policy on the same maps, litter and noise.

    python -m experiments.evaluate --agent lawnmower --preset large --episodes 40 --out runs/eval_lm
    python -m experiments.evaluate --compare lawnmower greedy random --preset small --out runs/cmp

Protocol (paper section 5, Table 1 and Figures 12, 14, 19, 20):
* Maps: episode i uses map i mod N of the evaluation bank, in orientation 0.
  The default bank is the held-out validation split of the shipped real maps
  (`--maps validation`); `--maps all` takes every shipped map; a path takes a
  map file or a folder of map files (sorted by name).
* Randomness: episode i has the key fold_in(PRNGKey(seed), i), split into the
  litter key, the policy's init key and the rollout key; step t uses
  fold_in(rollout key, t), split into the policy's key and the env's key.
  So the litter depends only on (seed, episode), and every agent also sees the
  same sensor-noise stream (common random numbers).
* Start: the policy's `start`: the map centre for learned agents, greedy and
  random, the corner (x = 0, y = 1) for the lawn mower; always at the preset's
  altitude with the identity attitude.
* Collisions are not permitted: the env runs with collision_mode="forbid", so
  an illegal action is replaced by a uniformly random legal one.
* Steps: `--steps`, by default the preset's max_steps (800 small, 400 large).
  Episodes are never cut short (truncation does not stop the rollout).
* Metrics per episode and step t = 0..T (t = 0: before the first step):
  litter found (true positives at b >= 0.999), false positives, entropy left
  (nats, summed over cells), discovered cells (h <= 0.001).

All episodes run as one jitted rollout: `lax.scan` over a chunk of steps,
`vmap` over episodes; chunks follow each other with a progress bar.
`evaluate(...)` is the same protocol as a Python function (for periodic
validation in a training loop); it returns a `Results` of NumPy arrays.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import re
import sys
from pathlib import Path
from typing import Any, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from agents.policies import BUILTIN, LAWN_MOWER_START, Policy, builtin_policy, with_breaker
from mapping_jax import env
from mapping_jax.litter import place_litter
from mapping_jax.cli import exit_with_error
from mapping_jax.maps import MapBank, default_bank, load_bank, shipped_split, validate_source
from mapping_jax.observation import observe
from mapping_jax.types import EnvParams

EARLY_STEP = 50  # Table 1: litter found after 50 steps


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class Results:
    """Per-episode curves of one evaluation. E episodes, T steps, S snapshots; NumPy arrays.

    Curves have T + 1 entries: index t is the value after t steps (t = 0: the start).
    """

    name: str
    litter_found: np.ndarray  # (E, T + 1) int32 true positives (b >= belief_threshold and litter)
    false_positives: np.ndarray  # (E, T + 1) int32 cells at b >= threshold that are not litter
    entropy: np.ndarray  # (E, T + 1) float32 entropy left, nats summed over the map
    discovered: np.ndarray  # (E, T + 1) int32 cells with h <= entropy_threshold (|D|)
    positions: np.ndarray  # (E, T + 1, 3) int32 agent voxel after t steps
    actions: np.ndarray  # (E, T) int32 action taken at step t (after the forbid rule)
    collisions: np.ndarray  # (E, T) bool: the policy asked for an illegal action at step t
    rewards: np.ndarray  # (E, T) float32 env reward of step t
    map_ids: np.ndarray  # (E,) int32 index of the map in the bank
    map_source_ids: np.ndarray  # (E,) int32 the bank's id of that map (shipped maps: source file number)
    heights: np.ndarray  # (E, X, Y) int32 map of each episode
    litter: np.ndarray  # (E, X, Y) bool ground-truth litter of each episode
    snapshot_steps: np.ndarray  # (S,) int32 steps at which the belief was kept
    beliefs: np.ndarray  # (E, S, X, Y) float32 belief log-odds after snapshot_steps[s] steps
    total_litter: int  # litter items per map (63)

    @property
    def episodes(self) -> int:
        return self.litter_found.shape[0]

    @property
    def steps(self) -> int:
        return self.litter_found.shape[1] - 1

    def row(self, step: int) -> dict[str, float]:
        """Table-1 statistics of litter found after `step` steps (clipped to T)."""
        step = min(step, self.steps)
        found = self.litter_found[:, step].astype(np.float64)
        return {
            "step": int(step),
            "mean": float(found.mean()),
            "std": float(found.std()),
            "min": int(found.min()),
            "max": int(found.max()),
            "percent": float(100.0 * found.mean() / self.total_litter),
            "false_positives": float(self.false_positives[:, step].mean()),
            "entropy": float(self.entropy[:, step].mean()),
            "discovered": float(self.discovered[:, step].mean()),
        }

    def summary(self) -> dict[str, Any]:
        """Rows after 50 steps and at the end, plus how often the forbid rule fired."""
        return {
            "name": self.name,
            "episodes": self.episodes,
            "steps": self.steps,
            "after_50": self.row(EARLY_STEP),
            "end": self.row(self.steps),
            "illegal_requests_per_episode": float(self.collisions.sum(axis=1).mean()),
        }


# ---------------------------------------------------------------------------
# Policies as (static, dynamic) halves, so jit caches per policy structure
# ---------------------------------------------------------------------------

_DYNAMIC = object()  # marks the places of array leaves in the static half


def _is_array(x: Any) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def partition(tree: Any) -> tuple[tuple, list]:
    """Split a pytree into a hashable static half (structure, non-array leaves) and its array leaves."""
    leaves, treedef = jax.tree.flatten(tree)
    static = tuple(_DYNAMIC if _is_array(x) else x for x in leaves)
    return (treedef, static), [x for x in leaves if _is_array(x)]


def combine(static: tuple, dynamic: list) -> Any:
    """Inverse of `partition`."""
    treedef, static_leaves = static
    arrays = iter(dynamic)
    return jax.tree.unflatten(treedef, [next(arrays) if x is _DYNAMIC else x for x in static_leaves])


# ---------------------------------------------------------------------------
# The rollout
# ---------------------------------------------------------------------------


def start_xy(start: str | Sequence[int], params: EnvParams) -> tuple[int, int]:
    """(x, y) of a start: "centre" = (X // 2, Y // 2), "corner" = (0, 1), or an explicit pair."""
    size_x, size_y, _ = params.grid_shape
    if isinstance(start, str):
        if start == "centre":
            return size_x // 2, size_y // 2
        if start == "corner":
            return LAWN_MOWER_START
        raise ValueError(f"start must be 'centre', 'corner' or (x, y), got {start!r}")
    x, y = (int(v) for v in start)
    if not (0 <= x < size_x and 0 <= y < size_y):
        raise ValueError(f"start {start} is outside the {size_x} x {size_y} grid")
    return x, y


def evaluation_params(params: EnvParams, steps: int) -> EnvParams:
    """`params` as the protocol uses them: collisions forbidden, horizon >= steps."""
    return dataclasses.replace(params, collision_mode="forbid", max_steps=max(params.max_steps, steps))


def episode_keys(seed: int, episodes: chex.Array) -> tuple[chex.Array, chex.Array, chex.Array]:
    """(litter, policy-init, rollout) keys of each episode (E,): fold_in(PRNGKey(seed), i), split in 3."""
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), i), 3))(episodes)
    return keys[:, 0], keys[:, 1], keys[:, 2]


def step_keys(rollout_key: chex.PRNGKey, t: chex.Array) -> tuple[chex.Array, chex.Array]:
    """(policy key, env key) of step t of an episode."""
    key_act, key_env = jax.random.split(jax.random.fold_in(rollout_key, t))
    return key_act, key_env


@functools.partial(jax.jit, static_argnames=("static", "params", "start", "n_snapshots"))
def _setup(dynamic, maps, seed, episodes, *, static, params, start, n_snapshots):
    """Initial rollout carry of every episode: (obs, state, policy carry, rollout key, snapshots)."""
    policy_init = combine(static, dynamic)
    key_litter, key_init, key_rollout = episode_keys(seed, episodes)
    position = jnp.array([start[0], start[1], params.altitude], jnp.int32)

    def one(episode, key_litter, key_init, key_rollout):
        draw = maps.get(episode % maps.heights.shape[0], 0)
        litter = place_litter(key_litter, draw.heights, params)
        state = env.init_state(draw.heights, litter, position, params, draw.map_id, draw.augmentation)
        carry = policy_init(key_init, state, params)
        snapshots = jnp.zeros((n_snapshots,) + state.belief.shape, jnp.float32)
        return observe(state, params), state, carry, key_rollout, snapshots

    return jax.vmap(one)(episodes, key_litter, key_init, key_rollout)


@functools.partial(jax.jit, static_argnames=("static", "params", "n_steps", "snapshot_steps"))
def _run_chunk(dynamic, rollout, t0, *, static, params, n_steps, snapshot_steps):
    """Steps t0 .. t0 + n_steps - 1 of every episode; returns the new carry and per-step records."""
    policy_act = combine(static, dynamic)
    snapshot_at = jnp.asarray(snapshot_steps, jnp.int32)

    def one(rollout):
        def body(carry, t):
            obs, state, policy_carry, key, snapshots = carry
            key_act, key_env = step_keys(key, t)
            action, policy_carry = policy_act(key_act, obs, state, policy_carry, params)
            obs, state, reward, _, _, info = env.step(key_env, state, action, params)
            keep = (snapshot_at == t + 1)[:, None, None]
            snapshots = jnp.where(keep, state.belief[None], snapshots)
            record = {
                "litter_found": info["litter_found"],
                "false_positives": info["false_positives"],
                "entropy": info["entropy"],
                "discovered": info["discovered"],
                "positions": state.position,
                "actions": info["action_taken"],
                "collisions": info["collision"],
                "rewards": reward,
            }
            return (obs, state, policy_carry, key, snapshots), record

        return jax.lax.scan(body, rollout, t0 + jnp.arange(n_steps, dtype=jnp.int32))

    return jax.vmap(one)(rollout)


def default_snapshot_steps(steps: int, n: int = 8) -> tuple[int, ...]:
    """n steps spread evenly over 1..steps (Figure 20 shows 8 snapshots)."""
    return tuple(sorted({max(1, round(steps * (i + 1) / n)) for i in range(n)}))


def evaluate(
    policy: Policy,
    params: EnvParams,
    maps: Any,
    episodes: int = 40,
    steps: int | None = None,
    seed: int = 0,
    start: str | Sequence[int] | None = None,
    *,
    snapshot_steps: Sequence[int] | None = None,
    chunk: int = 50,
    progress: bool = False,
    name: str | None = None,
) -> Results:
    """Run the protocol (module docstring) for one policy and return its curves.

    Args:
      policy: the `Policy` to evaluate.
      params: env configuration (a preset); collisions are forbidden regardless.
      maps: a `MapBank` (anything with `.heights` (N, X, Y) and `.get(i, aug)`).
      episodes: E; episode i plays map i mod N.
      steps: T, by default `params.max_steps`.
      seed: litter and noise seed, shared by every agent evaluated with it.
      start: "centre", "corner" or (x, y); by default `policy.start`.
      snapshot_steps: steps after which the belief is stored (default: 8 evenly spread).
      chunk: steps per jitted scan between progress-bar updates (results do not depend on it).
      progress: show a tqdm bar.
      name: label of the results (default `policy.name`).
    """
    steps = params.max_steps if steps is None else int(steps)
    if steps < 1 or episodes < 1:
        raise ValueError(f"need steps >= 1 and episodes >= 1, got steps={steps}, episodes={episodes}")
    params = evaluation_params(params, steps)
    validate_source(maps, params)
    xy = start_xy(policy.start if start is None else start, params)
    snapshot_steps = tuple(int(s) for s in (default_snapshot_steps(steps) if snapshot_steps is None else snapshot_steps))
    if any(not 0 <= s <= steps for s in snapshot_steps):
        raise ValueError(f"snapshot steps must lie in 0..{steps}, got {snapshot_steps}")

    static_init, dynamic_init = partition(policy.init)
    static_act, dynamic_act = partition(policy.act)
    rollout = _setup(
        dynamic_init, maps, jnp.int32(seed), jnp.arange(episodes, dtype=jnp.int32),
        static=static_init, params=params, start=xy, n_snapshots=len(snapshot_steps),
    )
    initial_state = rollout[1]

    from tqdm.auto import tqdm

    # Equal chunks, so the scan compiles once; the few steps past `steps` are dropped.
    n_chunks = math.ceil(steps / max(1, chunk))
    length = math.ceil(steps / n_chunks)
    records = []
    with tqdm(total=steps, desc=f"evaluate {name or policy.name}", unit="step", disable=not progress) as bar:
        for i in range(n_chunks):
            rollout, record = _run_chunk(
                dynamic_act, rollout, jnp.int32(i * length),
                static=static_act, params=params, n_steps=length, snapshot_steps=snapshot_steps,
            )
            records.append(jax.device_get(record))
            bar.update(min(length, steps - i * length))

    per_step = {k: np.concatenate([r[k] for r in records], axis=1)[:, :steps] for k in records[0]}
    first = {
        "litter_found": initial_state.n_found,
        "false_positives": initial_state.n_false,
        "entropy": initial_state.entropy_sum,
        "discovered": initial_state.n_discovered,
        "positions": initial_state.position,
    }
    curves = {k: np.concatenate([np.asarray(v)[:, None], per_step[k]], axis=1) for k, v in first.items()}
    return Results(
        name=name or policy.name,
        **curves,
        actions=per_step["actions"],
        collisions=per_step["collisions"],
        rewards=per_step["rewards"],
        map_ids=np.asarray(initial_state.map_id),
        map_source_ids=np.asarray(getattr(maps, "ids", jnp.arange(maps.heights.shape[0])))[np.asarray(initial_state.map_id)],
        heights=np.asarray(initial_state.heights),
        litter=np.asarray(initial_state.litter),
        snapshot_steps=np.asarray(snapshot_steps, np.int32),
        beliefs=np.asarray(rollout[4]),
        total_litter=params.litter_count,
    )


def record_episode(
    policy: Policy,
    params: EnvParams,
    maps: Any,
    episode: int = 0,
    steps: int | None = None,
    seed: int = 0,
    start: str | Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Episode `episode` of `evaluate(...)` with the belief after every step (for GIFs).

    Returns heights (X, Y), litter (X, Y), beliefs (T + 1, X, Y) log-odds and
    positions (T + 1, 3): the same trajectory `evaluate` produces for it.
    """
    steps = params.max_steps if steps is None else int(steps)
    params = evaluation_params(params, steps)
    validate_source(maps, params)
    xy = start_xy(policy.start if start is None else start, params)
    static_init, dynamic_init = partition(policy.init)
    rollout = _setup(dynamic_init, maps, jnp.int32(seed), jnp.array([episode], jnp.int32),
                     static=static_init, params=params, start=xy, n_snapshots=0)

    @jax.jit
    def run(rollout):
        obs, state, carry, key, _ = jax.tree.map(lambda x: x[0], rollout)

        def body(c, t):
            obs, state, carry = c
            key_act, key_env = step_keys(key, t)
            action, carry = policy.act(key_act, obs, state, carry, params)
            obs, state, *_ = env.step(key_env, state, action, params)
            return (obs, state, carry), (state.belief, state.position)

        return state, jax.lax.scan(body, (obs, state, carry), jnp.arange(steps, dtype=jnp.int32))[1]

    state, (beliefs, positions) = jax.device_get(run(rollout))
    beliefs = np.concatenate([np.asarray(state.belief)[None], np.asarray(beliefs)])
    positions = np.concatenate([np.asarray(state.position)[None], np.asarray(positions)])
    return np.asarray(state.heights), np.asarray(state.litter), beliefs, positions


# ---------------------------------------------------------------------------
# Agents and maps by name
# ---------------------------------------------------------------------------


def load_agent(spec: str, params: EnvParams, breaker: bool | None = None) -> Policy:
    """A policy from its command-line name.

    Args:
      spec: "lawnmower", "random", "greedy" (optionally "+breaker"), or the path
        of a trained run directory, loaded with `agents.train.policy_from_run`.
      params: the env the policy will act in (a checkpoint must match its grid and actions).
      breaker: wrap with the oscillation breaker; None = the paper's protocol
        (on for trained agents, section 5.2; off for the built-in policies).
    """
    if spec.partition("+")[0] in BUILTIN:
        policy = builtin_policy(spec, params)
        return with_breaker(policy) if breaker and not spec.endswith("+breaker") else policy
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(
            f"agent {spec!r} is neither a built-in policy ({', '.join(BUILTIN)}) nor an existing run directory"
        )
    if not path.is_dir():
        raise ValueError(f"agent {spec!r} is a file; a trained agent is given by its run directory")
    from agents.train import policy_from_run

    policy, run_params = policy_from_run(path)
    for field in ("grid_shape", "action_set", "ray_accuracy", "n_beams"):
        if getattr(run_params, field) != getattr(params, field):
            raise ValueError(
                f"the agent in {spec!r} was trained with {field}={getattr(run_params, field)!r}, "
                f"the evaluation env has {getattr(params, field)!r} (choose the matching --preset)"
            )
    policy = policy._replace(name=path.name if policy.name == "policy" else policy.name)
    return with_breaker(policy) if (breaker is None or breaker) else policy


def resolve_maps(spec: str, params: EnvParams) -> MapBank:
    """The evaluation maps of `--maps`.

    "validation": the held-out split of the shipped real maps (`shipped_split`);
    "train": its training part; "all": the 107 distinct shipped maps;
    otherwise a map file or a folder of map files (.xyz, images, .npy/.npz),
    loaded in sorted order by `mapping_jax.maps.load_bank`.
    """
    if spec == "validation":
        return shipped_split(params)[1]
    if spec == "train":
        return shipped_split(params)[0]
    if spec in ("all", "default"):
        return default_bank(params, augment=False)
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"--maps {spec!r}: not validation/train/all, nor an existing map file or folder")
    return load_bank(path, params, augment=False)


# ---------------------------------------------------------------------------
# Reports
# ---------------------------------------------------------------------------


def table(results: Sequence[Results]) -> str:
    """Table 1 as text: litter found after 50 steps and at the end (mean, std, min, max, % of total)."""
    header = (
        f"{'agent':<24} | {'after 50 steps':^34} | {'at the end':^40} | {'FP':>4}\n"
        f"{'':<24} | {'mean':>6} {'std':>6} {'min':>4} {'max':>4} {'%':>5}     "
        f"| {'step':>5} {'mean':>6} {'std':>6} {'min':>4} {'max':>4} {'%':>5}     | {'end':>4}"
    )
    lines = [header, "-" * len(header.splitlines()[1])]
    for r in results:
        a, e = r.row(EARLY_STEP), r.row(r.steps)
        lines.append(
            f"{r.name:<24} | {a['mean']:6.1f} {a['std']:6.1f} {a['min']:4d} {a['max']:4d} {a['percent']:4.0f}%     "
            f"| {e['step']:5d} {e['mean']:6.1f} {e['std']:6.1f} {e['min']:4d} {e['max']:4d} {e['percent']:4.0f}%     "
            f"| {e['false_positives']:4.2f}"
        )
    return "\n".join(lines)


def safe_name(name: str) -> str:
    """A file-name-safe version of an agent label."""
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", name).strip("_") or "agent"


def write_curves_csv(results: Results, path: Path) -> None:
    """One row per step: mean/std/min/max of litter found, mean FP, entropy, discovered, then every episode."""
    found = results.litter_found
    columns = ["step", "litter_mean", "litter_std", "litter_min", "litter_max",
               "false_positives_mean", "entropy_mean", "discovered_mean"]
    columns += [f"litter_ep{i}" for i in range(results.episodes)]
    rows = [",".join(columns)]
    for t in range(results.steps + 1):
        stats = [t, found[:, t].mean(), found[:, t].std(), found[:, t].min(), found[:, t].max(),
                 results.false_positives[:, t].mean(), results.entropy[:, t].mean(), results.discovered[:, t].mean()]
        cells = [str(t)] + [f"{v:.4f}" for v in stats[1:]] + [str(int(v)) for v in found[:, t]]
        rows.append(",".join(cells))
    path.write_text("\n".join(rows) + "\n")


def write_report(
    results: Sequence[Results],
    out: Path,
    config: dict[str, Any],
    episode: int = 0,
    gif: dict[str, tuple] | None = None,
) -> dict[str, Any]:
    """metrics.json, curves_<agent>.csv and the PNGs (and GIFs) of an evaluation in `out`."""
    from experiments import plots

    out.mkdir(parents=True, exist_ok=True)
    metrics = {"config": config, "agents": {}}
    for r in results:
        stem = safe_name(r.name)
        write_curves_csv(r, out / f"curves_{stem}.csv")
        ep = min(episode, r.episodes - 1)
        plots.plot_trajectory_snapshots(
            r.heights[ep], r.litter[ep], r.beliefs[ep], r.snapshot_steps, r.positions[ep],
            out / f"trajectory_{stem}.png", title=f"{r.name}, episode {ep} (map {int(r.map_ids[ep])})",
        )
        plots.plot_voxels(
            r.heights[ep], r.litter[ep], r.beliefs[ep, -1], out / f"voxels_{stem}.png",
            title=f"{r.name}, episode {ep}, after {int(r.snapshot_steps[-1])} steps",
        )
        metrics["agents"][r.name] = {
            **r.summary(),
            "litter_found_end": r.litter_found[:, -1].tolist(),
            "litter_found_after_50": r.litter_found[:, min(EARLY_STEP, r.steps)].tolist(),
            "map_ids": r.map_ids.tolist(),
            "map_source_ids": r.map_source_ids.tolist(),
            "curve_mean": r.litter_found.mean(axis=0).round(3).tolist(),
        }
    for name, (heights, litter, beliefs, positions) in (gif or {}).items():
        plots.animate_episode(heights, litter, beliefs, positions, out / f"episode_{safe_name(name)}.gif", title=name)
    curves = {r.name: r.litter_found for r in results}
    plots.plot_litter_panels(curves, out / "litter_vs_steps.png", total=results[0].total_litter)
    if len(results) > 1:
        plots.plot_litter_overlay(curves, out / "litter_vs_steps_compare.png", total=results[0].total_litter)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "table.txt").write_text(table(results) + "\n")
    return metrics


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Evaluate agents with the protocol of section 5 (Table 1, Figures 12/14/19/20).",
    )
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--agent", help=f"{'|'.join(BUILTIN)} (optionally +breaker) or a trained run directory")
    who.add_argument("--compare", nargs="+", metavar="AGENT", help="several agents, one table and overlaid plot")
    parser.add_argument("--preset", choices=("small", "large"), default="large")
    parser.add_argument("--maps", default="validation",
                        help="'validation' (the 40 held-out shipped maps, default), 'train', 'all', or a map file/folder")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override an EnvParams field of the preset, e.g. --set 'grid_shape=(16, 16, 24)'")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--steps", type=int, default=None, help="steps per episode (default: the preset's max_steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--breaker", choices=("auto", "on", "off"), default="auto",
                        help="oscillation breaker: auto = on for trained agents only (section 5.2)")
    parser.add_argument("--episode-view", type=int, default=0, help="episode shown in the trajectory/voxel plots")
    parser.add_argument("--gif", action="store_true", help="also write an animated GIF of that episode per agent")
    parser.add_argument("--chunk", type=int, default=50, help="steps per jitted scan (progress granularity)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """{"field": value} from "field=value" strings; values are Python literals (numbers, tuples, strings)."""
    import ast

    fields = {f.name for f in dataclasses.fields(EnvParams)}
    overrides = {}
    for item in items:
        field, sep, text = item.partition("=")
        field = field.strip()
        if not sep or field not in fields:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
        try:
            overrides[field] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            overrides[field] = text.strip()  # a bare word, e.g. action_set=planar8
    return overrides


def check_arguments(args: argparse.Namespace) -> None:
    """Raise a ValueError naming the first impossible count among the arguments."""
    for name in ("episodes", "steps", "chunk"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name} must be >= 1, got {value}")
    if not 0 <= args.episode_view < args.episodes:
        raise ValueError(f"--episode-view must be an episode in 0..{args.episodes - 1}, got {args.episode_view}")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The command line; an ordinary mistake ends in one `error:` line and exit status 2."""
    args = build_parser().parse_args(argv)
    try:
        check_arguments(args)
        return run(args)
    except (ValueError, OSError) as error:  # MapFormatError is a ValueError; FileNotFoundError an OSError
        exit_with_error(error)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate the agents of the parsed command line and write the report."""
    overrides = parse_overrides(args.overrides)
    params = EnvParams.preset(args.preset, **overrides)
    maps = resolve_maps(args.maps, params)
    steps = params.max_steps if args.steps is None else args.steps
    breaker = {"auto": None, "on": True, "off": False}[args.breaker]
    specs = args.compare or [args.agent]
    results, gifs = [], {}
    for spec in specs:
        policy = load_agent(spec, params, breaker=breaker)
        r = evaluate(policy, params, maps, args.episodes, steps, args.seed,
                     chunk=args.chunk, progress=not args.no_progress)
        results.append(r)
        if args.gif:
            gifs[r.name] = record_episode(policy, params, maps, args.episode_view, steps, args.seed)
    config = {
        "agents": specs, "preset": args.preset, "overrides": overrides, "maps": args.maps, "n_maps": int(maps.heights.shape[0]),
        "episodes": args.episodes, "steps": steps, "seed": args.seed, "breaker": args.breaker,
        "collision_mode": "forbid", "litter_per_map": params.litter_count,
        "belief_threshold": params.belief_threshold,
    }
    metrics = write_report(results, args.out, config, episode=args.episode_view, gif=gifs)
    print(f"{args.preset} preset, {args.episodes} episodes on {maps.heights.shape[0]} maps ({args.maps}), "
          f"{steps} steps, seed {args.seed}")
    print(table(results))
    print(f"wrote {args.out}/metrics.json, curves_*.csv and plots")
    return metrics


if __name__ == "__main__":
    main(sys.argv[1:])
