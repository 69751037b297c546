"""The evaluation protocol of section 5: every policy on the same maps, litter and noise.

    results = evaluate(policy, params, maps, episodes=40)      # a Results of NumPy curves
    results.summary()                                          # Table-1 rows after 50 steps and at the end

The command line is `python -m experiments.evaluate` (reports: `agents.reports`).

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
`validate` is the protocol as the training loop runs it on the held-out
maps (greedy Q-policy, oscillation breaker on). `coverage_entropy_left` is
the coverage gridworld's counterpart (Figures 7-8): what a greedy policy
leaves unvisited on each layout.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from agents.policies import LAWN_MOWER_START, Policy, greedy_legal, q_policy, with_breaker
from mapping_jax import env
from mapping_jax import gridworld as gw
from mapping_jax.litter import place_litter
from mapping_jax.maps import validate_source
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
    validate_source(maps, params)  # grid and height range: a ValueError naming the problem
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


def oscillation_steps(positions: np.ndarray, window: int, max_revisits: int = 5) -> np.ndarray:
    """(E, T + 1) bool: after t steps, the breaker's condition holds (`agents.policies.oscillating`).

    positions: (E, T + 1, 3) voxels after t steps (`Results.positions`); the
    window holds the positions after the last `window` steps, the current one
    included (`EnvParams.breaker_window`): the condition is that one of them
    occurs more than max_revisits + 1 times. For Figure 13 and for counting
    how often a policy without the breaker gets stuck.
    """
    positions = np.asarray(positions)
    episodes, length, _ = positions.shape
    stuck = np.zeros((episodes, length), bool)
    for t in range(length):
        recent = positions[:, max(0, t - window + 1): t + 1]  # (E, w, 3)
        same = np.all(recent[:, :, None, :] == recent[:, None, :, :], axis=-1)  # (E, w, w)
        stuck[:, t] = (same.sum(axis=2) - 1 > max_revisits).any(axis=1)
    return stuck


# ---------------------------------------------------------------------------
# Periodic validation of a training run
# ---------------------------------------------------------------------------


def validate(config, apply_fn, variables, maps, episodes: int | None = None) -> dict[str, Any]:
    """Greedy policy (noise off, breaker on) on the validation maps: Table-1 rows after 50 steps and at the
    end, and at step 350 where episodes are longer (the learning target of the large preset).

    config: the run's `TrainConfig`; apply_fn(variables, obs) -> q (`agents.runs.GreedyQ`);
    episodes: by default `config.schedule.eval_episodes`.
    """
    policy = with_breaker(q_policy(apply_fn, variables, name=config.name))
    params = config.env.eval_params()
    episodes = config.schedule.eval_episodes if episodes is None else episodes
    results = evaluate(policy, params, maps, episodes=episodes, steps=params.max_steps, seed=0)
    summary = results.summary()
    rows = {"after_50": summary["after_50"], "end": summary["end"]}
    if params.max_steps > 350:
        rows["at_350"] = results.row(350)
    return {**rows, "illegal_requests_per_episode": summary["illegal_requests_per_episode"]}


# ---------------------------------------------------------------------------
# The coverage gridworld (paper section 4, Figures 7-8)
# ---------------------------------------------------------------------------


def coverage_entropy_left(q_fn: Callable[[chex.Array], chex.Array], layouts: chex.Array, steps: int,
                          episodes: int, seed: int = 0) -> np.ndarray:
    """(L, E, H, W) entropy left per cell after `steps` greedy moves, E episodes on each of L layouts.

    q_fn(obs (H, W, 3)) -> (4,) Q-values; the policy takes the best legal move
    (collisions forbidden), so what is left is what it chose not to visit.
    Episode e of every layout starts from the free cell drawn by
    `fold_in(PRNGKey(seed), e)`: every policy and layout sees the same starts.
    """
    layouts = jnp.asarray(layouts, bool)
    chex.assert_rank(layouts, 3)
    params = gw.GridParams(max_steps=steps, collision_mode="forbid")

    def episode(obstacles, e):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), e)
        cell = jax.random.categorical(key, jnp.where(obstacles.reshape(-1), -jnp.inf, 0.0))
        state = gw.init_state(obstacles, jnp.stack([cell // obstacles.shape[1], cell % obstacles.shape[1]]))

        def move(state, key):
            action = greedy_legal(q_fn(gw.observe(state, params)), gw.legal_action_mask(state, params))
            return gw.step(key, state, action, params)[1], None

        state, _ = jax.lax.scan(move, state, jax.random.split(key, steps))
        return gw.entropy(state, params)

    per_layout = jax.vmap(lambda obstacles: jax.vmap(lambda e: episode(obstacles, e))(jnp.arange(episodes)))
    return np.asarray(jax.jit(per_layout)(layouts))
