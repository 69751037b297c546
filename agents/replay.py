"""Replay memory in device arrays: storage, sum-tree PER, rank-based PER, n-step returns.

Everything is functional (state in, state out) and jittable; capacities,
batch sizes and tree depths are static (read from array shapes), all
randomness comes from explicit jax.random keys.

Performance note: call the add / update functions inside the trainer's
jitted `lax.scan` (or a jitted step with the state donated,
`jax.jit(..., donate_argnums=0)`); then XLA updates the buffers in place.
A jitted call that neither scans nor donates copies the whole buffer.

Pieces:

* `Storage` - fixed-capacity circular storage of any pytree of arrays.
* Proportional PER (Schaul et al. 2016) - `PrioritizedReplay`, a sum tree
  kept in one array; `per_init`, `per_add`, `per_sample`, `per_update`.
* Rank-based PER (the paper, eq. 21: p_i = 1/rank(i)^alpha) -
  `RankReplay`; `rank_init`, `rank_add`, `rank_sample`, `rank_update`,
  `rank_rerank`, `rank_maybe_rerank`; `rank_leaf_values` turns |delta| into
  rank^-alpha priorities for a sum tree (`sum_tree_build`) when the
  sampleable slots are not one contiguous ring (the trainer's layout).
* n-step returns - `n_step_return` (pure function of a window) and the
  per-env ring `NStepRing` (`nstep_init`, `nstep_push`, `nstep_emit`).
* `bytes_per_item`, `linear_schedule` (for the IS exponent beta).

Importance-sampling weights (eq. 22): w_i = (1 / (N P(i)))^beta with N the
current number of stored items, normalised by the largest w in the sampled
batch (as in Dopamine), so w <= 1.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array
PyTree = Any


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def bytes_per_item(example_item: PyTree) -> int:
    """Bytes one stored item takes, summed over the leaves of `example_item`.

    `example_item` is one item (no batch axis): arrays or anything with
    `.shape` and `.dtype` (e.g. jax.ShapeDtypeStruct). Priority bookkeeping
    comes on top: sum-tree PER adds 2 * next_pow2(capacity) * 4 bytes
    (about 8-11 bytes per item), rank-based PER 12 bytes per item.
    """
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(example_item)))


def linear_schedule(step: Array | int, start: float, end: float, num_steps: int) -> Array:
    """start -> end linearly over `num_steps`, then constant (e.g. PER beta0 -> 1)."""
    fraction = jnp.clip(jnp.asarray(step, jnp.float32) / num_steps, 0.0, 1.0)
    return start + fraction * (end - start)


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


def importance_weights(probabilities: Array, size: Array, beta: Array | float) -> Array:
    """Eq. 22 normalised by the batch max: (N P(i))^-beta / max_j (N P(j))^-beta."""
    weights = (size * probabilities) ** (-beta)
    return weights / jnp.max(weights)


# ---------------------------------------------------------------------------
# Storage
# ---------------------------------------------------------------------------


class Storage(struct.PyTreeNode):
    """Circular storage of `capacity` items of a fixed pytree structure.

    items: pytree, every leaf (capacity, ...).
    next_index: () int32, slot the next item goes to.
    size: () int32, number of valid items (saturates at capacity).
    """

    items: PyTree
    next_index: Array
    size: Array

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.items)[0].shape[0]


def storage_init(example_item: PyTree, capacity: int) -> Storage:
    """Zero-filled storage for `capacity` copies of `example_item` (one item, no batch axis)."""
    items = jax.tree.map(lambda x: jnp.zeros((capacity,) + tuple(x.shape), x.dtype), example_item)
    return Storage(items=items, next_index=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def storage_add(storage: Storage, batch: PyTree) -> tuple[Storage, Array]:
    """Write a batch of B items (leaves (B, ...)) at the next B slots, wrapping around.

    Requires B <= capacity. Returns (new storage, slot indices (B,) int32).
    """
    capacity = storage.capacity
    batch_size = jax.tree.leaves(batch)[0].shape[0]
    indices = (storage.next_index + jnp.arange(batch_size, dtype=jnp.int32)) % capacity
    items = jax.tree.map(lambda buf, x: buf.at[indices].set(x.astype(buf.dtype)), storage.items, batch)
    return (
        Storage(
            items=items,
            next_index=(storage.next_index + batch_size) % capacity,
            size=jnp.minimum(storage.size + batch_size, capacity),
        ),
        indices,
    )


def storage_get(storage: Storage, indices: Array) -> PyTree:
    """Gather items at `indices` (B,) -> pytree with leaves (B, ...)."""
    return jax.tree.map(lambda buf: buf[indices], storage.items)


class ReplaySample(NamedTuple):
    """A sampled minibatch.

    indices: (B,) int32 slots (pass them back to the priority update).
    items: pytree with leaves (B, ...).
    probabilities: (B,) float32 sampling probability P(i) of each slot.
    weights: (B,) float32 normalised importance weights (eq. 22), max 1.
    """

    indices: Array
    items: PyTree
    probabilities: Array
    weights: Array


# ---------------------------------------------------------------------------
# Proportional PER with a sum tree
# ---------------------------------------------------------------------------


class PrioritizedReplay(struct.PyTreeNode):
    """Proportional PER: P(i) = p_i^alpha / sum_k p_k^alpha (eq. 21).

    tree: (2 L,) float32 sum tree, L = next power of two >= capacity. Node 1
      is the root, node k has children 2k and 2k+1, leaf of slot i is node
      L + i and holds p_i^alpha (0 for empty slots and padding). Node 0 is
      unused. Every internal node is always recomputed as the float32 sum of
      its two children (never updated by adding deltas), so there is no
      drift: the root equals a fresh tree-sum of the leaves after any number
      of updates.
    max_priority: () float32, largest p^alpha seen; new items get it.
    """

    storage: Storage
    tree: Array
    max_priority: Array

    @property
    def num_leaves(self) -> int:
        return self.tree.shape[0] // 2


def per_init(example_item: PyTree, capacity: int) -> PrioritizedReplay:
    """Empty proportional PER for `capacity` items shaped like `example_item`."""
    num_leaves = 1 << max(0, int(capacity - 1).bit_length())
    return PrioritizedReplay(
        storage=storage_init(example_item, capacity),
        tree=jnp.zeros((2 * num_leaves,), jnp.float32),
        max_priority=jnp.ones((), jnp.float32),
    )


def sum_tree_set(tree: Array, slots: Array, leaf_values: Array) -> Array:
    """Set leaves `slots` (B,) to `leaf_values` (B,) and refresh their root paths.

    Duplicate slots: the last one in the batch wins. All B paths are
    refreshed level by level, vectorised over the batch: parent = left +
    right, so duplicate parents receive identical values and the scatter is
    well defined. Cost: log2(L) gathers/scatters of B elements.
    """
    num_leaves = tree.shape[0] // 2
    depth = num_leaves.bit_length() - 1
    nodes = slots.astype(jnp.int32) + num_leaves
    tree = tree.at[nodes].set(_last_occurrence_values(slots, leaf_values.astype(tree.dtype)))
    for _ in range(depth):
        nodes = nodes // 2
        tree = tree.at[nodes].set(tree[2 * nodes] + tree[2 * nodes + 1])
    return tree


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

    start = (jnp.ones((batch_size,), jnp.int32), u, jnp.zeros((batch_size,)), jnp.zeros((batch_size,)))
    nodes, _, mass, root = jax.lax.fori_loop(0, depth, descend, start)
    return nodes - num_leaves, mass / root


def per_add(replay: PrioritizedReplay, batch: PyTree) -> PrioritizedReplay:
    """Insert B items (leaves (B, ...)) with the current max priority."""
    storage, slots = storage_add(replay.storage, batch)
    priorities = jnp.full(slots.shape, replay.max_priority)
    return replay.replace(storage=storage, tree=sum_tree_set(replay.tree, slots, priorities))


def per_sample(replay: PrioritizedReplay, key: Array, batch_size: int, beta: Array | float) -> ReplaySample:
    """Sample `batch_size` items proportionally to priority, with IS weights.

    The buffer must hold at least one item. `batch_size` must be static.
    """
    slots, probabilities = sum_tree_sample(replay.tree, key, batch_size)
    return ReplaySample(
        indices=slots,
        items=storage_get(replay.storage, slots),
        probabilities=probabilities,
        weights=importance_weights(probabilities, replay.storage.size, beta),
    )


def per_update(
    replay: PrioritizedReplay,
    indices: Array,
    priorities: Array,
    alpha: float = 0.6,
    eps: float = 1e-6,
) -> PrioritizedReplay:
    """Set the priority of slots `indices` (B,) to (priorities + eps)^alpha.

    `priorities` (B,) >= 0 are raw priorities, e.g. |TD error|, |delta_N| of
    eq. 31, or the C51 cross-entropy. Duplicate indices: the last wins.
    """
    leaf_values = (jnp.abs(priorities) + eps) ** alpha
    return replay.replace(
        tree=sum_tree_set(replay.tree, indices, leaf_values),
        max_priority=jnp.maximum(replay.max_priority, jnp.max(leaf_values)),
    )


# ---------------------------------------------------------------------------
# Rank-based PER
# ---------------------------------------------------------------------------


class RankReplay(struct.PyTreeNode):
    """Rank-based PER: P(rank r) = r^-alpha / sum_{k<=N} k^-alpha (eq. 21, p = 1/rank^alpha).

    The ranking (slots sorted by |delta| descending) is recomputed only by
    `rank_rerank`, every M updates (a full argsort: ~0.7 s at 1e6 here).
    Between re-ranks the rank list is, conceptually,

        [items added since the last re-rank, newest first] + [last ranking]

    i.e. new items are treated as top priority (rank 1, 2, ...), which is
    the rank-based analogue of inserting with max priority. At the next
    re-rank their |delta| is +inf until they have been trained on, so
    untrained items stay on top. Approximation when the buffer is full:
    overwritten slots also keep their old position in the last ranking
    until the next re-rank (and the last n_new entries of that ranking drop
    out of reach), which only perturbs probabilities between re-ranks.

    abs_td: (capacity,) float32 latest |delta| per slot (+inf: never
      trained, -inf: empty).
    slot_by_rank: (capacity,) int32, slot of rank r+1 at the last re-rank.
    rank_cdf: (capacity,) float32 cumulative sum_{k<=r+1} k^-alpha (float32:
      at 1e6 ranks single tail ranks get their probability only to ~20%,
      but every stratum of the batch is exact to float32 precision).
    num_new: () int32 items added since the last re-rank (<= capacity).
    alpha: static float, the rank exponent.
    """

    storage: Storage
    abs_td: Array
    slot_by_rank: Array
    rank_cdf: Array
    num_new: Array
    alpha: float = struct.field(pytree_node=False, default=0.7)


def rank_init(example_item: PyTree, capacity: int, alpha: float = 0.7) -> RankReplay:
    """Empty rank-based PER; `alpha` is fixed here (it shapes the rank CDF)."""
    ranks = np.arange(1, capacity + 1, dtype=np.float64)
    return RankReplay(
        storage=storage_init(example_item, capacity),
        abs_td=jnp.full((capacity,), -jnp.inf, jnp.float32),
        slot_by_rank=jnp.arange(capacity, dtype=jnp.int32),
        rank_cdf=jnp.asarray(np.cumsum(ranks**-alpha), jnp.float32),
        num_new=jnp.zeros((), jnp.int32),
        alpha=float(alpha),
    )


def rank_add(replay: RankReplay, batch: PyTree) -> RankReplay:
    """Insert B items; they rank on top (newest first) until the next re-rank."""
    storage, slots = storage_add(replay.storage, batch)
    return replay.replace(
        storage=storage,
        abs_td=replay.abs_td.at[slots].set(jnp.inf),
        num_new=jnp.minimum(replay.num_new + slots.shape[0], storage.capacity),
    )


def rank_sample(replay: RankReplay, key: Array, batch_size: int, beta: Array | float) -> ReplaySample:
    """Stratified sampling of ranks from the r^-alpha CDF, with IS weights.

    Rank r (0-based) < num_new maps to the r-th newest item; otherwise to
    slot_by_rank[r - num_new]. The buffer must hold at least one item.
    """
    size = replay.storage.size
    capacity = replay.storage.capacity
    total = replay.rank_cdf[size - 1]
    u = (jnp.arange(batch_size) + jax.random.uniform(key, (batch_size,))) / batch_size * total
    ranks = jnp.minimum(jnp.searchsorted(replay.rank_cdf, u, side="right"), size - 1).astype(jnp.int32)
    newest = (replay.storage.next_index - 1 - ranks) % capacity
    ranked = replay.slot_by_rank[jnp.clip(ranks - replay.num_new, 0, capacity - 1)]
    slots = jnp.where(ranks < replay.num_new, newest, ranked)
    probabilities = (ranks + 1.0) ** -replay.alpha / total
    return ReplaySample(
        indices=slots,
        items=storage_get(replay.storage, slots),
        probabilities=probabilities,
        weights=importance_weights(probabilities, size, beta),
    )


def rank_update(replay: RankReplay, indices: Array, abs_td: Array) -> RankReplay:
    """Record |delta| (B,) for slots `indices` (B,); takes effect at the next re-rank.

    Duplicate indices: the last wins.
    """
    return replay.replace(abs_td=set_last_wins(replay.abs_td, indices, jnp.abs(abs_td)))


def rank_rerank(replay: RankReplay) -> RankReplay:
    """Sort all slots by |delta| descending (empty slots last); resets num_new."""
    order = jnp.argsort(-replay.abs_td).astype(jnp.int32)
    return replay.replace(slot_by_rank=order, num_new=jnp.zeros((), jnp.int32))


def rank_leaf_values(abs_td: Array, alpha: float) -> Array:
    """Rank-based priorities for a sum tree: (N,) |delta| -> (N,) rank^-alpha (eq. 21).

    Rank 1 is the largest |delta| (ties: lower slot first, the order of
    `rank_rerank`); +inf (never trained) ranks on top, -inf marks a slot that
    is not sampleable and gets 0. For buffers whose sampleable slots are not
    one contiguous ring (so `rank_sample` does not apply): put these values in
    a sum tree and sample it with `sum_tree_sample`.
    """
    order = jnp.argsort(-abs_td).astype(jnp.int32)
    by_rank = jnp.arange(1, abs_td.shape[0] + 1, dtype=jnp.float32) ** -alpha
    by_rank = jnp.where(abs_td[order] > -jnp.inf, by_rank, 0.0)
    return jnp.zeros_like(by_rank).at[order].set(by_rank)


def rank_maybe_rerank(replay: RankReplay, update_step: Array, every: int) -> RankReplay:
    """`rank_rerank` when update_step % every == 0 (lax.cond: only one branch runs).

    Under `jax.vmap` with a batched `update_step` the cond becomes a select
    and the sort runs every step: keep the counter unbatched (shared by all
    seeds) or re-rank outside the vmap.
    """
    return jax.lax.cond(update_step % every == 0, rank_rerank, lambda r: r, replay)


# ---------------------------------------------------------------------------
# n-step returns
# ---------------------------------------------------------------------------


def n_step_return(
    rewards: Array,
    terminated: Array,
    truncated: Array,
    discount: float,
) -> tuple[Array, Array, Array]:
    """n-step return of the transition starting at step 0 of a window, per env.

    Window step k (0..n-1) is the transition (s_k, a_k, r_k, s_{k+1}) of one
    env; terminated[k] means s_{k+1} is terminal, truncated[k] means the
    episode was cut by the time limit after step k (s_{k+1} is a normal
    state; with auto-reset the env's returned next observation is already
    the *next* episode's first state). Let K = 1 + the first k with
    terminated or truncated, or K = n if the episode runs through. Then

      return             = sum_{k<K} gamma^k r_k
      bootstrap_discount = 0 if terminated[K-1] else gamma^K
      last_step          = K - 1: bootstrap from s_{last_step + 1}, the next
                           state of window step K-1 - for a truncation this
                           must be the *final* state before the reset, so the
                           trainer stores it (not the reset observation).

    Args:
      rewards: (n, B) float.
      terminated, truncated: (n, B) bool.
      discount: gamma.
    Returns:
      (return (B,) float32, bootstrap_discount (B,) float32, last_step (B,) int32).
    """
    n = rewards.shape[0]
    episode_end = (terminated | truncated).astype(jnp.int32)
    ended_before = (jnp.cumsum(episode_end, axis=0) - episode_end) > 0  # (n, B)
    included = ~ended_before
    powers = discount ** jnp.arange(n, dtype=jnp.float32)  # (n,)
    n_step = jnp.sum(jnp.where(included, powers[:, None] * rewards, 0.0), axis=0)
    num_steps = jnp.sum(included, axis=0).astype(jnp.int32)  # K in 1..n
    hit_terminal = jnp.any(included & terminated, axis=0)
    bootstrap_discount = jnp.where(hit_terminal, 0.0, discount ** num_steps.astype(jnp.float32))
    return n_step.astype(jnp.float32), bootstrap_discount.astype(jnp.float32), num_steps - 1


class NStepRing(struct.PyTreeNode):
    """The last n steps of each of B envs, oldest first.

    payload: pytree, leaves (n, B, ...): whatever the trainer needs from a
      step, typically {obs_t, action_t, next_obs_t} in compact form, where
      next_obs_t is the real final state when the step was truncated.
    rewards: (n, B) float32; terminated, truncated: (n, B) bool.
    num_pushed: () int32 steps pushed so far, saturating at n.
    """

    payload: PyTree
    rewards: Array
    terminated: Array
    truncated: Array
    num_pushed: Array

    @property
    def n(self) -> int:
        return self.rewards.shape[0]


class NStepTransition(NamedTuple):
    """One n-step transition per env, starting at the ring's oldest step.

    first: payload of the oldest step (leaves (B, ...)): take s_t, a_t here.
    last: payload of window step `last_step` (leaves (B, ...)): take the
      bootstrap state s_{t+K} = its next_obs here.
    n_step_return: (B,) float32; bootstrap_discount: (B,) float32.
    valid: () bool, False while the ring is still filling (first n-1 pushes):
      do not store those.
    """

    first: PyTree
    last: PyTree
    n_step_return: Array
    bootstrap_discount: Array
    valid: Array


def nstep_init(example_payload: PyTree, n: int) -> NStepRing:
    """Empty ring; `example_payload` has leaves (B, ...) (one step of B envs)."""
    num_envs = jax.tree.leaves(example_payload)[0].shape[0]
    return NStepRing(
        payload=jax.tree.map(lambda x: jnp.zeros((n,) + tuple(x.shape), x.dtype), example_payload),
        rewards=jnp.zeros((n, num_envs), jnp.float32),
        terminated=jnp.zeros((n, num_envs), bool),
        truncated=jnp.zeros((n, num_envs), bool),
        num_pushed=jnp.zeros((), jnp.int32),
    )


def nstep_push(ring: NStepRing, payload: PyTree, reward: Array, terminated: Array, truncated: Array) -> NStepRing:
    """Append one env step (payload leaves (B, ...), reward/flags (B,)), dropping the oldest."""

    def shift(buffer: Array, new: Array) -> Array:
        return jnp.concatenate([buffer[1:], new[None].astype(buffer.dtype)], axis=0)

    return NStepRing(
        payload=jax.tree.map(shift, ring.payload, payload),
        rewards=shift(ring.rewards, reward),
        terminated=shift(ring.terminated, terminated),
        truncated=shift(ring.truncated, truncated),
        num_pushed=jnp.minimum(ring.num_pushed + 1, ring.n),
    )


def nstep_emit(ring: NStepRing, discount: float) -> NStepTransition:
    """The n-step transition that starts at the ring's oldest step, for every env.

    Push then emit once per env step: every step becomes the start of
    exactly one transition, n-1 steps later; episode ends inside the window
    cut the return (see `n_step_return`), so nothing crosses into the next
    episode.
    """
    returns, bootstrap_discount, last_step = n_step_return(ring.rewards, ring.terminated, ring.truncated, discount)
    env = jnp.arange(ring.rewards.shape[1])
    return NStepTransition(
        first=jax.tree.map(lambda x: x[0], ring.payload),
        last=jax.tree.map(lambda x: x[last_step, env], ring.payload),
        n_step_return=returns,
        bootstrap_discount=bootstrap_discount,
        valid=ring.num_pushed >= ring.n,
    )
