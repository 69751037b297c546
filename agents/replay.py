"""The replay memory the learner uses: compact rows, PER (sum tree or rank), n-step targets, IS weights.

    fns = make_replay(config, env)
    replay = fns.init()                                       # empty
    replay = fns.store(replay, env_state, reward, terminated, truncated, info)   # one row: every env's step
    batch = fns.sample(key, replay, beta)                     # PER minibatch with n-step targets
    replay = fns.update(replay, batch, signal)                # new priorities from |delta| (eq. 31)
    replay = fns.rerank(replay)                               # rank scheme: leaves <- rank^-alpha (eq. 21)

Rows (`Rows`): one row per iteration, one column per env. A row stores the
*state* s_t compactly (`env.compact`, e.g. quantised belief log-odds, map id
and pose; the observation is rebuilt by `env.expand`) with the action
actually taken, reward, terminated/truncated flags and, in collision-free
training, the illegal action that was requested (Figure 9): each row holds
two sampleable transitions, the illegal one (s, a_illegal, r = -1, terminal)
and the legal one (s, a_taken, r, s'), sharing the stored state.

PER: the 2 transitions of every (row, env) are the slots of one sum tree
(`sum_tree_*`, sampled stratified). "proportional" keeps p^alpha in the
leaves, p = (signal + eps), updated after every gradient step; "rank" (the
paper, eq. 21) keeps rank^-alpha of the latest signal, re-ranked every
`rank_every` updates. IS weights (eq. 22): w_i = (N P(i))^-beta normalised by
the batch max (as in Dopamine), so w <= 1.

Timeouts are not terminal: a truncated episode's transitions bootstrap. The
final state of a truncated episode is not stored (the row after it holds the
next episode's first state), so its last transition is never sampled and the
n-step returns before it are cut short to bootstrap at the last stored state.

Performance: everything is functional and jittable; call it inside a jitted
step with the state donated, so XLA updates the buffers in place.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from agents.config import TrainConfig
from mapping_jax.parallel import ENV_AXIS

Array = jax.Array


# ---------------------------------------------------------------------------
# PER primitives: sum tree, rank priorities, IS weights, deterministic scatters
# ---------------------------------------------------------------------------


def num_leaves_for(num_slots: int) -> int:
    """Leaves of a sum tree over `num_slots` slots: the next power of two."""
    return 1 << max(0, int(num_slots - 1).bit_length())


def set_last_wins(array: Array, indices: Array, values: Array) -> Array:
    """array.at[indices].set(values) with duplicates resolved deterministically (the last wins).

    array (N,), indices (B,), values (B,) -> (N,).
    """
    return array.at[indices].set(_last_occurrence_values(indices, values.astype(array.dtype)))


def _last_occurrence_values(indices: Array, values: Array) -> Array:
    """For each j, the value of the *last* k with indices[k] == indices[j].

    Scattering the result makes duplicate indices deterministic (the last
    write in the batch wins) instead of relying on XLA's unspecified order.
    indices (B,), values (B,) -> (B,). A (B, B) comparison for small batches,
    a stable sort for large ones (e.g. filling a whole buffer at once).
    """
    batch = indices.shape[0]
    if batch <= 512:
        same = indices[:, None] == indices[None, :]  # (B, B)
        last = jnp.max(jnp.where(same, jnp.arange(batch)[None, :], -1), axis=1)
        return values[last]
    order = jnp.argsort(indices, stable=True)
    sorted_indices = indices[order]
    last_in_group = jnp.searchsorted(sorted_indices, sorted_indices, side="right") - 1
    return jnp.zeros_like(values).at[order].set(values[order[last_in_group]])


def importance_weights(probabilities: Array, size: Array, beta: Array | float, axis_name: str | None = None) -> Array:
    """Eq. 22 normalised by the batch max: (N P(i))^-beta / max_j (N P(j))^-beta.

    With `axis_name` (inside `jax.shard_map`), the max is over the whole batch of every device.
    """
    weights = (size * probabilities) ** (-beta)
    top = jnp.max(weights)
    return weights / (top if axis_name is None else jax.lax.pmax(top, axis_name))


def sum_tree_set(tree: Array, slots: Array, leaf_values: Array) -> Array:
    """Set leaves `slots` (B,) to `leaf_values` (B,) and refresh their root paths.

    Duplicate slots: the last one in the batch wins. All B paths are
    refreshed level by level, vectorised over the batch: parent = left +
    right, so duplicate parents receive identical values and the scatter is
    well defined. Cost: log2(L) gathers/scatters of B elements, in a
    `fori_loop` (unrolled, a call site took 2.5x as long to compile at 512k leaves).
    """
    num_leaves = tree.shape[0] // 2
    depth = num_leaves.bit_length() - 1
    leaves = slots.astype(jnp.int32) + num_leaves
    tree = tree.at[leaves].set(_last_occurrence_values(slots, leaf_values.astype(tree.dtype)))

    def refresh(level: Array, tree: Array) -> Array:
        nodes = leaves >> (level + 1)  # the parents `level + 1` levels above the leaves
        return tree.at[nodes].set(tree[2 * nodes] + tree[2 * nodes + 1])

    return jax.lax.fori_loop(0, depth, refresh, tree)


def sum_tree_build(leaf_values: Array, num_leaves: int) -> Array:
    """A fresh sum tree (2 num_leaves,) whose first N leaves are `leaf_values` (N,), the rest 0.

    Built bottom-up level by level (parent = left + right, like `sum_tree_set`),
    so it is bitwise the tree that setting every leaf one by one would give.
    """
    level = jnp.zeros((num_leaves,), jnp.float32).at[: leaf_values.shape[0]].set(leaf_values.astype(jnp.float32))
    levels = [level]
    while level.shape[0] > 1:
        level = level[0::2] + level[1::2]
        levels.append(level)
    return jnp.concatenate([jnp.zeros((1,), jnp.float32)] + levels[::-1])


def sum_tree_sample(tree: Array, key: Array, batch_size: int) -> tuple[Array, Array]:
    """Stratified sampling: one slot from each of `batch_size` equal slices of the total.

    Target mass u_b = (b + U_b) / B * total, U_b ~ U[0, 1); descend from the
    root, going right when u >= left sum (then u -= left sum). A child with
    zero mass is never entered (guards float round-off at slice ends), so a
    slot with zero priority is never returned while the total is positive.
    Returns (slots (batch_size,) int32, probabilities leaf / total (batch_size,)).

    In-place note: XLA fuses reads of `tree` into their consumers; if such a
    consumer runs after a priority update in the same jitted step, XLA
    copies the whole tree every step (3.5 ms instead of ~40 us at 1.5M
    slots). So all reads happen inside one `fori_loop` whose outputs are
    fresh buffers, and the leaf values come out of the descent rather than
    from a second gather.
    """
    num_leaves = tree.shape[0] // 2
    depth = num_leaves.bit_length() - 1
    if depth == 0:  # capacity 1: the root is the only leaf
        return jnp.zeros((batch_size,), jnp.int32), jnp.ones((batch_size,))
    total = tree[1]
    u = (jnp.arange(batch_size) + jax.random.uniform(key, (batch_size,))) / batch_size * total

    def descend(level, carry):
        nodes, u, mass, root = carry
        left = tree[2 * nodes]
        right = tree[2 * nodes + 1]
        go_right = ((u >= left) & (right > 0)) | (left <= 0)
        return (
            2 * nodes + go_right.astype(jnp.int32),
            jnp.where(go_right, u - left, u),
            jnp.where(go_right, right, left),
            # Level 0 reads the root's children; their float32 sum is exactly
            # tree[1] (parents are stored as left + right). Taking the total
            # from inside the loop keeps every read of `tree` in the loop.
            jnp.where(level == 0, left + right, root),
        )

    # *_like(u): under shard_map the carry varies over devices as u does
    start = (jnp.ones_like(u, jnp.int32), u, jnp.zeros_like(u), jnp.zeros_like(u))
    nodes, _, mass, root = jax.lax.fori_loop(0, depth, descend, start)
    return nodes - num_leaves, mass / root


def rank_leaf_values(signal: Array, alpha: float) -> Array:
    """Rank-based priorities for the sum tree: (N,) signal -> (N,) rank^-alpha (eq. 21).

    Rank 1 is the largest signal (ties: lower slot first); +inf (never
    trained) ranks on top, -inf marks a slot that is not sampleable and gets 0.
    """
    order = jnp.argsort(-signal).astype(jnp.int32)
    by_rank = jnp.arange(1, signal.shape[0] + 1, dtype=jnp.float32) ** -alpha
    by_rank = jnp.where(signal[order] > -jnp.inf, by_rank, 0.0)
    return jnp.zeros_like(by_rank).at[order].set(by_rank)


# ---------------------------------------------------------------------------
# The learner's replay
# ---------------------------------------------------------------------------


@struct.dataclass
class Rows:
    """Replay storage, every leaf (R, B, ...): R time rows, B envs (one column per env)."""

    state: Any  # env.compact(s_t), leaves (R, B, ...)
    action: Array  # (R, B) int8, the action taken (legal in collision-free training)
    illegal_action: Array  # (R, B) int8, the requested illegal action (valid where `collision`)
    reward: Array  # (R, B) float32, reward of the action taken
    terminated: Array  # (R, B) bool, the taken transition ended the episode (terminal)
    truncated: Array  # (R, B) bool, episode cut by the time limit after this step (not terminal)
    collision: Array  # (R, B) bool, an illegal action was requested and stored (collision-free only)


@struct.dataclass
class Replay:
    """Rows plus PER over their S = R * B * 2 transitions.

    Slot of (row, env, kind) is (row * B + env) * 2 + kind, kind 0 = legal,
    1 = illegal; its tree leaf holds the sampling priority (0 = not
    sampleable). "rank": items that became sampleable since the last
    re-rank get the rank-1 value.
    """

    rows: Rows
    tree: Array  # (2 L,) float32 sum tree over the S slots, L = next power of two >= S
    max_priority: Array  # () float32 leaf value of new items (p^alpha units; 1 = rank 1 in rank mode)
    signal: Array  # (S,) float32 latest priority signal per slot (+inf: new, -inf: not sampleable); (0,) if proportional
    ptr: Array  # () int32, next row to write
    count: Array  # () int32, rows written so far (saturates at R)

    @property
    def priority(self) -> Array:
        """(R, B, 2) leaf values of [legal, illegal] transitions (a view for tests / inspection)."""
        rows_cap, num_envs = self.rows.reward.shape
        num_leaves = self.tree.shape[0] // 2
        return self.tree[num_leaves:num_leaves + rows_cap * num_envs * 2].reshape(rows_cap, num_envs, 2)


class Batch(NamedTuple):
    """A sampled minibatch (shapes for batch size M)."""

    obs: Array  # (M, *obs_shape)
    action: Array  # (M,) int32
    ret: Array  # (M,) float32, n-step discounted return
    discount: Array  # (M,) float32, gamma^k, 0 if terminal
    next_obs: Array  # (M, *obs_shape), the bootstrap state (dummy where discount = 0)
    weight: Array  # (M,) float32 IS weights, 0 for invalid items
    row: Array  # (M,) int32
    column: Array  # (M,) int32, env * 2 + (0 legal | 1 illegal)
    slot: Array  # (M,) int32 PER slot, row * 2B + column


class ReplayFns(NamedTuple):
    """What `make_replay` returns; see the module docstring."""

    init: Callable[[], Replay]
    store: Callable[..., Replay]
    sample: Callable[[Array, Replay, Array], Batch]
    update: Callable[[Replay, Batch, Array], Replay]
    rerank: Callable[[Replay], Replay]


def make_replay(config: TrainConfig, env) -> ReplayFns:
    """The replay functions for `config` (replay and schedule parts) and a `agents.envs.LearnerEnv`.

    With `schedule.devices` = D > 1 these are one device's part of a replay split
    by env columns (`agents.learner` runs them under `jax.shard_map`): each
    device stores its num_envs / D envs and samples batch_size / D items from
    its own sum tree; the IS weights are normalised by the max over all devices.
    """
    rc = config.replay
    devices = config.schedule.devices
    num_envs, rows_cap = config.schedule.num_envs // devices, config.buffer_rows
    batch_size = rc.batch_size // devices
    axis_name = ENV_AXIS if devices > 1 else None
    num_slots = rows_cap * num_envs * 2
    num_leaves = num_leaves_for(num_slots)
    rank_mode = rc.scheme == "rank"
    penalty = jnp.float32(env.collision_penalty)

    def slot_of(row: Array, env_index: Array, kind: Array | int) -> Array:
        """PER slot (int32, broadcast shape) of transition `kind` (0 legal, 1 illegal) of (row, env)."""
        return ((row * num_envs + env_index) * 2 + kind).astype(jnp.int32)

    def init() -> Replay:
        _, example = jax.eval_shape(env.reset, jax.random.key(0))
        record = jax.eval_shape(env.compact, example)
        empty = lambda shape, dtype: jnp.zeros((rows_cap, num_envs) + tuple(shape), dtype)
        rows = Rows(
            state=jax.tree.map(lambda x: empty(x.shape, x.dtype), record),
            action=empty((), jnp.int8),
            illegal_action=empty((), jnp.int8),
            reward=empty((), jnp.float32),
            terminated=empty((), bool),
            truncated=empty((), bool),
            collision=empty((), bool),
        )
        return Replay(
            rows=rows,
            tree=jnp.zeros((2 * num_leaves,), jnp.float32),
            max_priority=jnp.ones((), jnp.float32),
            signal=jnp.full((num_slots if rank_mode else 0,), -jnp.inf, jnp.float32),
            ptr=jnp.zeros((), jnp.int32),
            count=jnp.zeros((), jnp.int32),
        )

    def store(replay: Replay, env_state, reward, terminated, truncated, info) -> Replay:
        """Write row `ptr`: state s_t of every env (batched `env_state`) and what happened after it."""
        collision = info["collision"] & config.env.collision_free
        row = Rows(
            state=jax.vmap(env.compact)(env_state),
            action=info["action_taken"].astype(jnp.int8),
            illegal_action=info["action_requested"].astype(jnp.int8),
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            truncated=truncated,
            collision=collision,
        )
        ptr = replay.ptr
        rows = jax.tree.map(lambda buf, new: jax.lax.dynamic_update_index_in_dim(buf, new, ptr, 0), replay.rows, row)
        initial = jnp.float32(1.0) if rc.priority == "uniform" else replay.max_priority
        # The legal transition of row ptr needs s_{t+1} (the next row): it becomes
        # sampleable when that row is written, i.e. now for row ptr - 1, unless that
        # row was cut by the time limit (its next state was not stored; its legal
        # slot is still 0 from when it was written). Row ptr is overwritten: its
        # legal slot waits for the next row, its illegal one is sampleable where
        # an illegal action was stored.
        prev = (ptr - 1) % rows_cap
        prev_ok = (replay.count > 0) & ~replay.rows.truncated[prev]
        column = jnp.arange(num_envs)
        slots = jnp.concatenate([slot_of(prev, column, 0), slot_of(ptr, column, 0), slot_of(ptr, column, 1)])  # (3B,)
        sampleable = jnp.concatenate([jnp.broadcast_to(prev_ok, (num_envs,)), jnp.zeros((num_envs,), bool), collision])
        tree = sum_tree_set(replay.tree, slots, jnp.where(sampleable, initial, 0.0))
        signal = replay.signal
        if rank_mode:  # new items rank on top until trained on; the rest drop out of the next ranking
            signal = signal.at[slots].set(jnp.where(sampleable, jnp.inf, -jnp.inf))
        return replay.replace(rows=rows, tree=tree, signal=signal, ptr=(ptr + 1) % rows_cap,
                              count=jnp.minimum(replay.count + 1, rows_cap))

    def n_step_target(rows: Rows, row: Array, column: Array, avail: Array):
        """n-step return from row `row` of env `column` along the *taken* actions.

        avail: newer rows stored after `row`. Returns (ret, discount, bootstrap_row, valid).
        """
        ret = jnp.zeros((), jnp.float32)
        disc = jnp.ones((), jnp.float32)
        steps = jnp.zeros((), jnp.int32)
        stopped = jnp.zeros((), bool)
        terminal = jnp.zeros((), bool)
        for k in range(rc.n_step):
            idx = (row + k) % rows_cap
            term_k, trunc_k = rows.terminated[idx, column], rows.truncated[idx, column]
            # Transition row+k is usable if its next state is stored (or it is terminal).
            include = ~stopped & (k <= avail) & ~trunc_k & (term_k | (k + 1 <= avail))
            ret = ret + jnp.where(include, disc * rows.reward[idx, column], 0.0)
            disc = jnp.where(include, disc * rc.gamma, disc)
            steps = steps + include
            terminal = terminal | (include & term_k)
            stopped = stopped | ~include | term_k
        discount = jnp.where(terminal, 0.0, disc)
        return ret, discount, (row + steps) % rows_cap, steps > 0

    def sample(key: Array, replay: Replay, beta: Array) -> Batch:
        """PER minibatch of M = batch_size: stratified `sum_tree_sample` over the S slots.

        IS weights: eq. 22 normalised by the batch max, N = transitions stored
        (it cancels in the normalisation). Items with P = 0 (only if nothing is
        sampleable) get weight 0.
        """
        slot, prob = sum_tree_sample(replay.tree, key, batch_size)  # (M,), (M,)
        slot = jnp.minimum(slot, num_slots - 1)  # padding leaves are 0, never drawn; keeps gathers in range
        p_ok = prob > 0
        stored = (replay.count * num_envs).astype(jnp.float32)
        weight = importance_weights(jnp.where(p_ok, prob, jnp.max(prob)), jnp.maximum(stored, 1.0), beta, axis_name)
        row, column = slot // (2 * num_envs), slot % (2 * num_envs)
        env_index, illegal = column // 2, (column % 2) == 1
        rows = replay.rows
        avail = (replay.ptr - 1 - row) % rows_cap
        ret, discount, boot_row, valid = jax.vmap(functools.partial(n_step_target, rows))(row, env_index, avail)
        legal_action = rows.action[row, env_index].astype(jnp.int32)
        action = jnp.where(illegal, rows.illegal_action[row, env_index].astype(jnp.int32), legal_action)
        ret = jnp.where(illegal, penalty, ret)
        discount = jnp.where(illegal, 0.0, discount)
        boot_row = jnp.where(illegal, row, boot_row)
        valid = jnp.where(illegal, rows.collision[row, env_index], valid) & p_ok

        def obs_at(r, e):
            return env.expand(jax.tree.map(lambda x: x[r, e], rows.state))

        obs = jax.vmap(obs_at)(row, env_index)
        next_obs = jax.vmap(obs_at)(boot_row, env_index)
        return Batch(obs, action, ret, discount, next_obs, jnp.where(valid, weight, 0.0), row, column, slot)

    def update(replay: Replay, batch: Batch, signal: Array) -> Replay:
        """New priorities from the raw signal (M,) >= 0 of the sampled items (eq. 31, |TD| or loss).

        Invalid items (weight 0) only come from slots with priority 0: they
        keep 0. Rank scheme: the tree changes at the next `rerank`. Duplicate
        slots: the last one in the batch wins.
        """
        valid = batch.weight > 0
        if rank_mode:
            return replay.replace(signal=set_last_wins(replay.signal, batch.slot, jnp.where(valid, signal, -jnp.inf)))
        if rc.priority == "uniform":
            new_p = jnp.ones_like(signal)
        else:
            new_p = (signal + rc.eps) ** rc.alpha
        tree = sum_tree_set(replay.tree, batch.slot, jnp.where(valid, new_p, 0.0))
        max_priority = jnp.maximum(replay.max_priority, jnp.max(jnp.where(valid, new_p, 0.0)))
        return replay.replace(tree=tree, max_priority=max_priority)

    def rerank(replay: Replay) -> Replay:
        """Rank scheme: leaves <- rank^-alpha of the signal over the sampleable slots (eq. 21); a full sort."""
        if not rank_mode:
            return replay
        return replay.replace(tree=sum_tree_build(rank_leaf_values(replay.signal, rc.alpha), num_leaves))

    return ReplayFns(init=init, store=store, sample=sample, update=update, rerank=rerank)


def bytes_per_transition(config: TrainConfig, env) -> int:
    """Replay bytes per stored env step (one row entry, incl. its share of the PER bookkeeping)."""
    _, example = jax.eval_shape(env.reset, jax.random.key(0))
    record = jax.eval_shape(env.compact, example)
    state = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(record))
    entries = config.buffer_rows * config.schedule.num_envs
    tree = 2 * num_leaves_for(2 * entries) * 4 / entries  # sum tree, ~8-16 bytes
    signal = 2 * 4 if config.replay.scheme == "rank" else 0
    return state + 1 + 1 + 4 + 3 + math.ceil(tree) + signal
