"""DDDQN and Rainbow for underwater mapping, PureJaxRL style (paper sections 3-5).

    config = get_config("cpu")
    fns = make_train(config, train_maps)
    state = fns.init(jax.random.PRNGKey(0))           # TrainState (one seed)
    state, metrics = fns.chunk(state)                 # iterations_per_chunk env-batch steps, jitted
    states = fns.init_seeds(keys)                     # leading seed axis
    states, metrics = fns.chunk_seeds(states)         # the same chunk under vmap

One *iteration* of the chunk's `lax.scan`:

1. act in the `num_envs` envs at once: one network call on the whole batch;
   greedy in Q (noisy head for Rainbow) with entropy-dependent epsilon
   eps = theta / H(s) (eq. 30), theta decaying exponentially, eps = 0 after
   `exploration_off_step`;
2. step all envs with auto-reset;
3. store the step in the replay ring (one row per iteration, one column per
   env). A row stores the *state* s_t compactly (quantised belief log-odds,
   map id + dihedral augmentation, pose: the observation is rebuilt from
   these and the map bank) with the action actually taken, reward,
   terminated/truncated flags and, in collision-free training, the illegal
   action that was requested (Figure 9): each row holds two sampleable
   transitions, the illegal one (s, a_illegal, r = -1, terminal) and the
   legal one (s, a_taken, r, s'), sharing the stored state;
4. every `env_steps_per_update` env steps, gradient updates on PER batches:
   n-step double-Q targets (C51 for Rainbow), IS-weighted loss, priorities
   from TD errors normalised by Q (eq. 31); copy the target net every
   `target_update_period` updates.

PER (`Replay`): the 2 transitions of every (row, env) are slots of one
`agents.replay` sum tree, sampled with `sum_tree_sample`. `per_scheme`
"proportional" keeps p^alpha in the leaves (updated after every gradient
step); "rank" (the paper, eq. 21) keeps rank^-alpha of the latest |delta|,
re-ranked every `rank_every` updates (`rerank`, called from the host loop).

Timeouts are not terminal: a truncated episode's transitions bootstrap. The
final state of a truncated episode is not stored (the row after it holds the
next episode's first state), so its last transition is never sampled and the
n-step returns before it are cut short to bootstrap at the last stored state.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from agents.config import TrainConfig
from agents.losses import categorical_double_q, double_q_td_error, weighted_td_loss
from agents.networks import QNetwork, categorical_support
from agents.replay import (importance_weights, rank_leaf_values, set_last_wins, sum_tree_build,
                           sum_tree_sample, sum_tree_set)
from mapping_jax.env import step_auto_reset, reset
from mapping_jax.maps.bank import validate_source
from mapping_jax.observation import observe
from mapping_jax.types import EnvParams, EnvState

Array = jax.Array
Variables = dict[str, Any]


# ---------------------------------------------------------------------------
# Compact replay storage
# ---------------------------------------------------------------------------


@struct.dataclass
class Rows:
    """Replay storage, every leaf (R, B, ...): R time rows, B envs (one column per env)."""

    belief: Array  # (R, B, X, Y) int8 (quantised log-odds) or float16
    map_id: Array  # (R, B) int16
    augmentation: Array  # (R, B) int8
    position: Array  # (R, B, 3) int16
    rotation: Array  # (R, B, 3, 3) int8
    action: Array  # (R, B) int8, the action taken (legal in collision-free training)
    illegal_action: Array  # (R, B) int8, the requested illegal action (valid where `collision`)
    reward: Array  # (R, B) float32, reward of the action taken
    terminated: Array  # (R, B) bool, the taken transition ended the episode (terminal)
    truncated: Array  # (R, B) bool, episode cut by the time limit after this step (not terminal)
    collision: Array  # (R, B) bool, an illegal action was requested and stored (collision-free only)


@struct.dataclass
class Replay:
    """Rows plus PER over their S = R * B * 2 transitions (`agents.replay` sum tree).

    Slot of (row, env, kind) is (row * B + env) * 2 + kind, kind 0 = legal,
    1 = illegal; its tree leaf holds the sampling priority (0 = not
    sampleable). "proportional": leaf = p^alpha, p from TD errors (eq. 31).
    "rank": leaf = rank^-alpha of |delta| at the last re-rank (eq. 21, see
    `rerank`); items that became sampleable since get the rank-1 value.
    """

    rows: Rows
    tree: Array  # (2 L,) float32 sum tree over the S slots, L = next power of two >= S
    max_priority: Array  # () float32 leaf value of new items (p^alpha units; 1 = rank 1 in rank mode)
    abs_td: Array  # (S,) float32 latest priority signal per slot (+inf: new, -inf: not sampleable); (0,) if proportional
    ptr: Array  # () int32, next row to write
    count: Array  # () int32, rows written so far (saturates at R)

    @property
    def priority(self) -> Array:
        """(R, B, 2) leaf values of [legal, illegal] transitions (a view for tests / inspection)."""
        rows_cap, num_envs = self.rows.reward.shape
        num_leaves = self.tree.shape[0] // 2
        return self.tree[num_leaves:num_leaves + rows_cap * num_envs * 2].reshape(rows_cap, num_envs, 2)


@struct.dataclass
class TrainState:
    variables: Variables  # online net: {"params", ["spectral"]}
    target_variables: Variables
    opt_state: Any
    env_state: EnvState  # (B,) batched
    replay: Replay
    key: Array  # PRNGKey (2,) uint32
    env_steps: Array  # () int32, transitions collected (all envs)
    updates: Array  # () int32, gradient updates done
    iteration: Array  # () int32
    episode_return: Array  # (B,) float32, running undiscounted return


class Batch(NamedTuple):
    """A sampled minibatch (shapes for batch size M)."""

    obs: Array  # (M, X+2, Y+2, 5)
    action: Array  # (M,) int32
    ret: Array  # (M,) float32, n-step discounted return
    discount: Array  # (M,) float32, gamma^k, 0 if terminal
    next_obs: Array  # (M, X+2, Y+2, 5), the bootstrap state (dummy where discount = 0)
    weight: Array  # (M,) float32 IS weights, 0 for invalid items
    row: Array  # (M,) int32
    column: Array  # (M,) int32, env * 2 + (0 legal | 1 illegal)
    slot: Array  # (M,) int32 PER slot, row * 2B + column


class TrainFns(NamedTuple):
    """What `make_train` returns. All functions are jitted."""

    init: Callable[[Array], TrainState]
    chunk: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    rerank: Callable[[TrainState], TrainState]  # jitted, donated: rank mode re-rank (identity otherwise)
    init_seeds: Callable[[Array], TrainState]
    chunk_seeds: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    greedy_q: Callable[[Variables, Array], Array]  # (variables, obs (M,...)) -> q (M, A), noise off
    network: QNetwork
    env_params: EnvParams
    sample: Callable[[Array, Replay, Array], Batch]  # (key, replay, beta) -> Batch (for tests / inspection)
    act_block: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]  # jitted: iterations, no updates
    train_block: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]  # jitted: iterations + updates

    def block(self, ts: TrainState, learning: bool) -> tuple[TrainState, dict[str, Array]]:
        return (self.train_block if learning else self.act_block)(ts)


def make_network(config: TrainConfig, env_params: EnvParams) -> QNetwork:
    return QNetwork(
        num_actions=env_params.n_actions,
        torso=config.torso,
        dueling=config.dueling,
        distributional=config.distributional,
        noisy=config.noisy,
        num_atoms=config.num_atoms,
        v_min=config.v_min,
        v_max=config.v_max,
        sigma0=config.sigma0,
    )


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    adam = optax.adam(config.lr, eps=config.adam_eps)
    if config.max_grad_norm > 0:
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)
    return adam


def bytes_per_transition(config: TrainConfig) -> int:
    """Replay bytes per stored env step (one row entry, incl. its share of the PER bookkeeping)."""
    x, y, _ = config.env_params().grid_shape
    belief = x * y * (1 if config.belief_dtype == "int8" else 2)
    slots = 2 * config.buffer_rows * config.num_envs
    tree = 2 * _num_leaves(slots) * 4 / (config.buffer_rows * config.num_envs)  # sum tree, ~8-16 bytes
    abs_td = 2 * 4 if config.per_scheme == "rank" else 0
    return belief + 2 + 1 + 3 * 2 + 9 + 1 + 1 + 4 + 3 + math.ceil(tree) + abs_td


def _num_leaves(num_slots: int) -> int:
    """Leaves of the sum tree over `num_slots` slots (next power of two, as `replay.per_init`)."""
    return 1 << max(0, int(num_slots - 1).bit_length())


# ---------------------------------------------------------------------------
# Exploration (eq. 30)
# ---------------------------------------------------------------------------


def exploration_on(config: TrainConfig, env_steps: Array) -> Array:
    """() bool: exploration (epsilon and, optionally, acting noise) still switched on."""
    if config.exploration_off_step == 0:
        return jnp.ones((), bool)
    return env_steps < config.exploration_off_step


def theta(config: TrainConfig, env_steps: Array) -> Array:
    """theta(t) = theta0 * theta_final^(t / theta_decay_steps): exponential decay."""
    progress = env_steps.astype(jnp.float32) / config.theta_decay_steps
    return jnp.float32(config.theta_start()) * jnp.float32(config.theta_final) ** progress


def epsilon(config: TrainConfig, env_steps: Array, entropy_sum: Array) -> Array:
    """Per-env exploration probability, same shape as `entropy_sum` (H(s), nats).

    "entropy": eps = clip(theta(t) / H(s), 0, 1) (eq. 30); "linear": eps_start
    -> eps_final over theta_decay_steps; "none": 0. Always 0 once exploration
    is off.
    """
    if config.exploration == "entropy":
        eps = theta(config, env_steps) / jnp.maximum(entropy_sum, 1e-6)
    elif config.exploration == "linear":
        frac = jnp.minimum(env_steps.astype(jnp.float32) / config.theta_decay_steps, 1.0)
        eps = config.eps_start + frac * (config.eps_final - config.eps_start) + 0.0 * entropy_sum
    else:
        eps = jnp.zeros_like(entropy_sum)
    eps = jnp.clip(eps, 0.0, 1.0)
    return jnp.where(exploration_on(config, env_steps), eps, 0.0)


# ---------------------------------------------------------------------------
# make_train
# ---------------------------------------------------------------------------


def make_train(config: TrainConfig, train_maps: Any) -> TrainFns:
    """Build the jitted init / chunk functions for `config` on the map source `train_maps`.

    `train_maps` needs `sample(key) -> MapDraw` (for resets) and
    `get(map_id, aug) -> MapDraw` (to rebuild stored observations): a MapBank.
    """
    env_params = config.env_params()
    validate_source(train_maps, env_params)
    network = make_network(config, env_params)
    optimizer = make_optimizer(config)
    num_envs, rows_cap = config.num_envs, config.buffer_rows
    size_x, size_y, _ = env_params.grid_shape
    support = categorical_support(config.num_atoms, config.v_min, config.v_max)
    belief_scale = 127.0 / config.belief_clip
    penalty = jnp.float32(env_params.collision_penalty)
    num_slots = rows_cap * num_envs * 2
    num_leaves = _num_leaves(num_slots)
    rank_mode = config.per_scheme == "rank"

    def slot_of(row: Array, env: Array, kind: Array | int) -> Array:
        """PER slot (int32, broadcast shape) of transition `kind` (0 legal, 1 illegal) of (row, env)."""
        return ((row * num_envs + env) * 2 + kind).astype(jnp.int32)

    # ---- compact states ------------------------------------------------------
    def compress_belief(belief: Array) -> Array:
        clipped = jnp.clip(belief, -config.belief_clip, config.belief_clip)
        if config.belief_dtype == "int8":
            return jnp.round(clipped * belief_scale).astype(jnp.int8)
        return clipped.astype(jnp.float16)

    def expand_belief(stored: Array) -> Array:
        if config.belief_dtype == "int8":
            return stored.astype(jnp.float32) / belief_scale
        return stored.astype(jnp.float32)

    def observe_stored(belief, map_id, augmentation, position, rotation) -> Array:
        """Rebuild one observation from its compact fields (unbatched)."""
        heights = train_maps.get(map_id.astype(jnp.int32), augmentation.astype(jnp.int32)).heights
        state = _ObsState(
            heights=heights,
            belief=expand_belief(belief),
            position=position.astype(jnp.int32),
            rotation=rotation.astype(jnp.int32),
        )
        return observe(state, env_params)

    observe_batch = jax.vmap(lambda s: observe(s, env_params))

    # ---- init ------------------------------------------------------------------
    def init(key: Array) -> TrainState:
        key, key_net, key_env = jax.random.split(key, 3)
        obs, env_state = jax.vmap(lambda k: reset(k, env_params, train_maps))(jax.random.split(key_env, num_envs))
        variables = network.init(key_net, obs[:1])
        variables = dict(variables)
        empty = lambda shape, dtype: jnp.zeros((rows_cap, num_envs) + shape, dtype)
        rows = Rows(
            belief=empty((size_x, size_y), jnp.int8 if config.belief_dtype == "int8" else jnp.float16),
            map_id=empty((), jnp.int16),
            augmentation=empty((), jnp.int8),
            position=empty((3,), jnp.int16),
            rotation=empty((3, 3), jnp.int8),
            action=empty((), jnp.int8),
            illegal_action=empty((), jnp.int8),
            reward=empty((), jnp.float32),
            terminated=empty((), bool),
            truncated=empty((), bool),
            collision=empty((), bool),
        )
        replay = Replay(
            rows=rows,
            tree=jnp.zeros((2 * num_leaves,), jnp.float32),
            max_priority=jnp.ones((), jnp.float32),
            abs_td=jnp.full((num_slots if rank_mode else 0,), -jnp.inf, jnp.float32),
            ptr=jnp.zeros((), jnp.int32),
            count=jnp.zeros((), jnp.int32),
        )
        return TrainState(
            variables=variables,
            target_variables=jax.tree.map(jnp.copy, variables),
            opt_state=optimizer.init(variables["params"]),
            env_state=env_state,
            replay=replay,
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((num_envs,), jnp.float32),
        )

    # ---- acting ------------------------------------------------------------------
    def q_values(variables: Variables, obs: Array, noise_key: Array | None) -> Array:
        return network.apply(variables, obs, noise_key=noise_key).q_values

    def act(key: Array, ts: TrainState) -> tuple[Array, Array]:
        """Actions (B,) int32 and epsilons (B,) for the current env states."""
        key_noise, key_explore, key_random = jax.random.split(key, 3)
        obs = observe_batch(ts.env_state)
        if config.noisy:
            noisy_on = exploration_on(config, ts.env_steps) if config.noisy_acting_off_with_exploration else True
            q = jax.lax.cond(
                noisy_on,
                lambda: q_values(ts.variables, obs, key_noise),
                lambda: q_values(ts.variables, obs, None),
            )
        else:
            q = q_values(ts.variables, obs, None)
        eps = epsilon(config, ts.env_steps, ts.env_state.entropy_sum)
        explore = jax.random.uniform(key_explore, (num_envs,)) < eps
        random_action = jax.random.randint(key_random, (num_envs,), 0, env_params.n_actions)
        return jnp.where(explore, random_action, jnp.argmax(q, axis=-1)).astype(jnp.int32), eps

    # ---- storing -------------------------------------------------------------------
    def store(replay: Replay, env_state: EnvState, reward, terminated, truncated, info) -> Replay:
        """Write row `ptr`: state s_t of every env and what happened after it."""
        collision = info["collision"] & config.collision_free
        row = Rows(
            belief=compress_belief(env_state.belief),
            map_id=env_state.map_id.astype(jnp.int16),
            augmentation=env_state.augmentation.astype(jnp.int8),
            position=env_state.position.astype(jnp.int16),
            rotation=env_state.rotation.astype(jnp.int8),
            action=info["action_taken"].astype(jnp.int8),
            illegal_action=info["action_requested"].astype(jnp.int8),
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            truncated=truncated,
            collision=collision,
        )
        ptr = replay.ptr
        rows = jax.tree.map(lambda buf, new: jax.lax.dynamic_update_index_in_dim(buf, new, ptr, 0), replay.rows, row)
        max_p = replay.max_priority
        initial = jnp.float32(1.0) if config.priority == "uniform" else max_p
        # The legal transition of row ptr needs s_{t+1} (the next row): it becomes
        # sampleable when that row is written, i.e. now for row ptr - 1, unless that
        # row was cut by the time limit (its next state was not stored).
        # (If it was cut, its legal slot is still 0 from when it was written.)
        # Row ptr is overwritten: its legal slot waits for the next row, its
        # illegal one is sampleable where an illegal action was stored.
        prev = (ptr - 1) % rows_cap
        prev_ok = (replay.count > 0) & ~replay.rows.truncated[prev]
        env = jnp.arange(num_envs)
        slots = jnp.concatenate([slot_of(prev, env, 0), slot_of(ptr, env, 0), slot_of(ptr, env, 1)])  # (3B,)
        sampleable = jnp.concatenate([jnp.broadcast_to(prev_ok, (num_envs,)), jnp.zeros((num_envs,), bool), collision])
        tree = sum_tree_set(replay.tree, slots, jnp.where(sampleable, initial, 0.0))
        abs_td = replay.abs_td
        if rank_mode:  # new items rank on top until trained on; the rest drop out of the next ranking
            abs_td = abs_td.at[slots].set(jnp.where(sampleable, jnp.inf, -jnp.inf))
        return replay.replace(
            rows=rows,
            tree=tree,
            abs_td=abs_td,
            ptr=(ptr + 1) % rows_cap,
            count=jnp.minimum(replay.count + 1, rows_cap),
        )

    # ---- sampling ----------------------------------------------------------------------
    def n_step_target(rows: Rows, row: Array, env: Array, avail: Array):
        """n-step return from row `row` of env `env` along the *taken* actions.

        avail: newer rows stored after `row`. Returns (ret, discount, bootstrap_row, valid).
        """
        ret = jnp.zeros((), jnp.float32)
        disc = jnp.ones((), jnp.float32)
        steps = jnp.zeros((), jnp.int32)
        stopped = jnp.zeros((), bool)
        terminal = jnp.zeros((), bool)
        for k in range(config.n_step):
            idx = (row + k) % rows_cap
            term_k, trunc_k = rows.terminated[idx, env], rows.truncated[idx, env]
            # Transition row+k is usable if its next state is stored (or it is terminal).
            include = ~stopped & (k <= avail) & ~trunc_k & (term_k | (k + 1 <= avail))
            ret = ret + jnp.where(include, disc * rows.reward[idx, env], 0.0)
            disc = jnp.where(include, disc * config.gamma, disc)
            steps = steps + include
            terminal = terminal | (include & term_k)
            stopped = stopped | ~include | term_k
        discount = jnp.where(terminal, 0.0, disc)
        return ret, discount, (row + steps) % rows_cap, steps > 0

    def sample(key: Array, replay: Replay, beta: Array) -> Batch:
        """PER minibatch of M = batch_size: stratified `sum_tree_sample` over the S slots.

        IS weights: eq. 22 normalised by the batch max (`replay.importance_weights`),
        N = transitions stored (it cancels in the normalisation). Items with P = 0
        (only if nothing is sampleable) get weight 0.
        """
        slot, prob = sum_tree_sample(replay.tree, key, config.batch_size)  # (M,), (M,)
        slot = jnp.minimum(slot, num_slots - 1)  # padding leaves are 0, never drawn; keeps gathers in range
        p_ok = prob > 0
        stored = (replay.count * num_envs).astype(jnp.float32)
        weight = importance_weights(jnp.where(p_ok, prob, jnp.max(prob)), jnp.maximum(stored, 1.0), beta)
        row, column = slot // (2 * num_envs), slot % (2 * num_envs)
        env, illegal = column // 2, (column % 2) == 1
        rows = replay.rows
        avail = (replay.ptr - 1 - row) % rows_cap
        ret, discount, boot_row, valid = jax.vmap(functools.partial(n_step_target, rows))(row, env, avail)
        legal_action = rows.action[row, env].astype(jnp.int32)
        action = jnp.where(illegal, rows.illegal_action[row, env].astype(jnp.int32), legal_action)
        ret = jnp.where(illegal, penalty, ret)
        discount = jnp.where(illegal, 0.0, discount)
        boot_row = jnp.where(illegal, row, boot_row)
        valid = jnp.where(illegal, rows.collision[row, env], valid) & p_ok

        def obs_at(r, e):
            return observe_stored(rows.belief[r, e], rows.map_id[r, e], rows.augmentation[r, e],
                                  rows.position[r, e], rows.rotation[r, e])

        obs = jax.vmap(obs_at)(row, env)
        next_obs = jax.vmap(obs_at)(boot_row, env)
        return Batch(obs, action, ret, discount, next_obs, jnp.where(valid, weight, 0.0), row, column, slot)

    # ---- learning ------------------------------------------------------------------------
    has_spectral = "spectral" in jax.eval_shape(init, jax.random.PRNGKey(0)).variables

    def loss_fn(params, ts: TrainState, batch: Batch, keys: Array):
        variables = {**ts.variables, "params": params}
        k_online, k_next, k_target = keys if config.noisy else (None, None, None)
        if has_spectral:
            out, new_state = network.apply(variables, batch.obs, noise_key=k_online,
                                           update_spectral=True, mutable=["spectral"])
        else:
            out, new_state = network.apply(variables, batch.obs, noise_key=k_online), {}
        frozen = jax.lax.stop_gradient(variables)
        next_online = network.apply(frozen, batch.next_obs, noise_key=k_next).q_values
        next_target = network.apply(ts.target_variables, batch.next_obs, noise_key=k_target)
        if config.distributional:
            res = categorical_double_q(out.logits, batch.action, batch.ret, batch.discount,
                                       next_target.logits, next_online, support)
            loss = jnp.sum(batch.weight * res.loss) / config.batch_size
            q_sa, td, item_loss = res.q_sa, res.target_q - res.q_sa, res.loss
        else:
            td, _ = double_q_td_error(out.q_values, batch.action, batch.ret, batch.discount,
                                      next_online, next_target.q_values)
            loss = weighted_td_loss(td, batch.weight, config.huber_delta or None)
            q_sa = jnp.take_along_axis(out.q_values, batch.action[:, None], axis=1)[:, 0]
            item_loss = jnp.square(td)
        return loss, (dict(new_state), jax.lax.stop_gradient(q_sa), jax.lax.stop_gradient(td),
                      jax.lax.stop_gradient(item_loss))

    def priority_signal(q_sa: Array, td: Array, item_loss: Array) -> Array:
        """(M,) raw priority |delta| >= 0 per item (eq. 31 for q_normalised; ones for uniform)."""
        if config.priority == "q_normalised":  # eq. 31
            return jnp.abs(td) / jnp.maximum(jnp.abs(q_sa), config.q_floor)
        if config.priority == "td":
            return jnp.abs(td)
        if config.priority == "loss":
            return item_loss
        return jnp.ones_like(td)

    def priorities(signal: Array) -> Array:
        """(M,) proportional leaf values p^alpha = (signal + eps)^alpha (1 for uniform)."""
        if config.priority == "uniform":
            return jnp.ones_like(signal)
        return (signal + config.priority_eps) ** config.priority_alpha

    def update(carry, key: Array, ts: TrainState):
        """One gradient update. carry = (variables, target, opt_state, updates, tree, max_priority, abs_td).

        The replay rows are read from `ts` (closed over, never written here), so
        XLA does not copy them through the loop.
        """
        variables, target_variables, opt_state, updates, tree, max_priority, abs_td = carry
        replay = ts.replay.replace(tree=tree, max_priority=max_priority, abs_td=abs_td)
        ts = ts.replace(variables=variables, target_variables=target_variables)
        key_sample, key_noise = jax.random.split(key)
        frac = jnp.minimum(ts.env_steps.astype(jnp.float32) / config.total_env_steps, 1.0)
        beta = config.priority_beta0 + (1.0 - config.priority_beta0) * frac
        batch = sample(key_sample, replay, beta)
        grads, (new_state, q_sa, td, item_loss) = jax.grad(loss_fn, has_aux=True)(
            variables["params"], ts, batch, jax.random.split(key_noise, 3))
        loss_value = jnp.sum(batch.weight * item_loss) / config.batch_size
        param_updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        variables = {**variables, **new_state, "params": optax.apply_updates(variables["params"], param_updates)}

        # Invalid items (weight 0) only come from slots with priority 0: they keep 0.
        signal = priority_signal(q_sa, td, item_loss)
        valid = batch.weight > 0
        if rank_mode:  # the tree changes at the next re-rank (`rerank`); duplicates: the last wins
            abs_td = set_last_wins(abs_td, batch.slot, jnp.where(valid, signal, -jnp.inf))
        else:
            new_p = priorities(signal)
            tree = sum_tree_set(tree, batch.slot, jnp.where(valid, new_p, 0.0))
            max_priority = jnp.maximum(max_priority, jnp.max(jnp.where(valid, new_p, 0.0)))

        updates = updates + 1
        copy = (updates % config.target_update_period) == 0
        target_variables = jax.tree.map(lambda t, o: jnp.where(copy, o, t), target_variables, variables)
        q_mean = jnp.sum(batch.weight * q_sa) / jnp.maximum(jnp.sum(batch.weight), 1e-6)
        carry = (variables, target_variables, opt_state, updates, tree, max_priority, abs_td)
        return carry, dict(loss=loss_value, q=q_mean)

    def learn(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """`updates_per_iteration` gradient updates (Python-unrolled, see `make_train`)."""
        key, key_learn = jax.random.split(ts.key)
        carry = (ts.variables, ts.target_variables, ts.opt_state, ts.updates,
                 ts.replay.tree, ts.replay.max_priority, ts.replay.abs_td)
        stats = []
        for key_update in jax.random.split(key_learn, config.updates_per_iteration):
            carry, info = update(carry, key_update, ts)
            stats.append(info)
        variables, target_variables, opt_state, updates, tree, max_priority, abs_td = carry
        ts = ts.replace(variables=variables, target_variables=target_variables, opt_state=opt_state,
                        updates=updates, key=key,
                        replay=ts.replay.replace(tree=tree, max_priority=max_priority, abs_td=abs_td))
        stats = jax.tree.map(lambda *x: jnp.mean(jnp.stack(x)), *stats)
        return ts, stats | {"n_updates": jnp.int32(config.updates_per_iteration)}

    # ---- one iteration: act, step, store ---------------------------------------------------
    def iteration(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        key, key_act, key_step = jax.random.split(ts.key, 3)
        action, eps = act(key_act, ts)
        step_env = lambda k, s, a: step_auto_reset(k, s, a, env_params, train_maps)
        _, next_env, reward, terminated, truncated, info = jax.vmap(step_env)(
            jax.random.split(key_step, num_envs), ts.env_state, action)
        replay = store(ts.replay, ts.env_state, reward, terminated, truncated, info)
        done = terminated | truncated
        episode_return = ts.episode_return + reward
        metrics = dict(
            episodes=jnp.sum(done),
            litter_found=jnp.sum(jnp.where(done, info["litter_found"], 0)),
            false_positives=jnp.sum(jnp.where(done, info["false_positives"], 0)),
            discovered=jnp.sum(jnp.where(done, info["discovered"], 0)),
            episode_return=jnp.sum(jnp.where(done, episode_return, 0.0)),
            collisions=jnp.sum(info["collision"]),
            epsilon=jnp.mean(eps),
            reward=jnp.mean(reward),
        )
        ts = ts.replace(
            env_state=next_env, replay=replay, key=key,
            env_steps=ts.env_steps + num_envs, iteration=ts.iteration + 1,
            episode_return=jnp.where(done, 0.0, episode_return),
        )
        return ts, metrics

    # ---- one block: iterations_per_update iterations, then the updates -----------------------
    def block(ts: TrainState, learning: bool) -> tuple[TrainState, dict[str, Array]]:
        """Act for `iterations_per_update` iterations, then (if `learning`) update.

        Loops are unrolled in Python on purpose: XLA:CPU runs convolution
        gradients 6-8x slower inside a while loop (lax.scan/fori_loop) than at
        the top level, so the chunk loop lives on the host (`chunk`).
        Metrics: (iterations_per_update,) per-iteration values plus scalars
        loss, q, n_updates.
        """
        stats = []
        for _ in range(config.iterations_per_update):
            ts, info = iteration(ts)
            stats.append(info)
        metrics = jax.tree.map(lambda *x: jnp.stack(x), *stats)
        if learning:
            ts, learn_stats = learn(ts)
        else:
            learn_stats = dict(loss=jnp.float32(0.0), q=jnp.float32(0.0), n_updates=jnp.int32(0))
        return ts, metrics | learn_stats

    def rerank(ts: TrainState) -> TrainState:
        """Rank mode: leaves <- rank^-alpha of abs_td over the sampleable slots (eq. 21); a full sort.

        Called from the host (`run_chunk`) every `rank_every` updates, so the
        decision never depends on a (vmap-batched) device counter.
        """
        if not rank_mode:
            return ts
        leaves = rank_leaf_values(ts.replay.abs_td, config.priority_alpha)
        return ts.replace(replay=ts.replay.replace(tree=sum_tree_build(leaves, num_leaves)))

    def learning_ready(iteration_index: int, k: int) -> bool:
        """Host-side: enough transitions stored after iterations [iteration_index, +k)."""
        return min(iteration_index + k, rows_cap) * num_envs >= config.learning_starts

    act_block = jax.jit(functools.partial(block, learning=False), donate_argnums=0)
    train_block = jax.jit(functools.partial(block, learning=True), donate_argnums=0)
    act_block_seeds = jax.jit(jax.vmap(functools.partial(block, learning=False)), donate_argnums=0)
    train_block_seeds = jax.jit(jax.vmap(functools.partial(block, learning=True)), donate_argnums=0)
    rerank_jit = jax.jit(rerank, donate_argnums=0)
    rerank_seeds = jax.jit(jax.vmap(rerank), donate_argnums=0)

    def run_chunk(ts: TrainState, seeds: bool) -> tuple[TrainState, dict[str, Array]]:
        """`iterations_per_chunk` iterations: a host loop over jitted blocks (state stays on device).

        Returns the state and metrics with a leading (iterations_per_chunk,) axis
        for per-iteration values (after a seed axis when `seeds`); learner
        values loss, q, n_updates are repeated over the block's iterations.
        In rank mode the replay is re-ranked before every learning block whose
        updates include a multiple of `rank_every` (counted on the host: all
        seeds do the same number of updates).
        """
        k = config.iterations_per_update
        start, updates = jax.device_get((ts.iteration, ts.updates))
        start, updates = (int(start[0]), int(updates[0])) if seeds else (int(start), int(updates))
        collected = []
        for first in range(start, start + config.iterations_per_chunk, k):
            ready = learning_ready(first, k)
            last = updates + config.updates_per_iteration - 1  # this block's updates: [updates, last]
            if ready and rank_mode and last // config.rank_every != (updates - 1) // config.rank_every:
                ts = (rerank_seeds if seeds else rerank_jit)(ts)
            fn = (train_block_seeds if ready else act_block_seeds) if seeds else (train_block if ready else act_block)
            ts, info = fn(ts)
            updates += config.updates_per_iteration if ready else 0
            collected.append(info)
        def gather(name, *values):
            if name in ("loss", "q"):  # one value per block -> repeated over its iterations
                return jnp.repeat(jnp.stack(values, axis=-1), k, axis=-1)
            if name == "n_updates":  # counted on the block's first iteration
                v = jnp.stack(values, axis=-1)[..., None]
                v = jnp.pad(v, [(0, 0)] * (v.ndim - 1) + [(0, k - 1)])
                return v.reshape(v.shape[:-2] + (-1,))
            return jnp.concatenate(values, axis=-1)

        metrics = {name: gather(name, *[c[name] for c in collected]) for name in collected[0]}
        return ts, metrics

    def greedy_q(variables: Variables, obs: Array) -> Array:
        return q_values(variables, obs, None)

    return TrainFns(
        init=jax.jit(init),
        rerank=rerank_jit,
        chunk=functools.partial(run_chunk, seeds=False),
        init_seeds=jax.jit(jax.vmap(init)),
        chunk_seeds=functools.partial(run_chunk, seeds=True),
        greedy_q=jax.jit(greedy_q),
        network=network,
        env_params=env_params,
        sample=jax.jit(sample),
        act_block=act_block,
        train_block=train_block,
    )


@struct.dataclass
class _ObsState:
    """The four EnvState fields `observe` reads (duck-typed stand-in)."""

    heights: Array
    belief: Array
    position: Array
    rotation: Array


def summarize_chunk(metrics: dict[str, Array]) -> dict[str, float]:
    """Reduce a chunk's stacked per-iteration metrics (host side) to scalars."""
    import numpy as np

    m = {k: np.asarray(v) for k, v in metrics.items()}
    episodes = float(m["episodes"].sum())
    n_upd = m["n_updates"]
    learned = n_upd > 0
    out = dict(
        episodes=episodes,
        collisions_per_step=float(m["collisions"].mean()),
        epsilon=float(m["epsilon"].mean()),
        reward_per_step=float(m["reward"].mean()),
        updates_in_chunk=float(n_upd.sum()),
        loss=float(m["loss"][learned].mean()) if learned.any() else math.nan,
        q=float(m["q"][learned].mean()) if learned.any() else math.nan,
    )
    for name in ("litter_found", "false_positives", "discovered", "episode_return"):
        out[name] = float(m[name].sum() / episodes) if episodes else math.nan
    return out


# ---------------------------------------------------------------------------
# Trained agents as evaluation policies
# ---------------------------------------------------------------------------

CONFIG_FILE = "config.json"
POLICY_DIR = "policy"  # online-network variables of the latest checkpoint (small)
CHECKPOINT_DIR = "checkpoints"


class GreedyQ:
    """apply_fn(variables, obs (M, X+2, Y+2, 5)) -> q (M, A) with the noise off (mean weights).

    One object per network, reused, so `agents.policies.q_policy` jits once.
    """

    def __init__(self, network: QNetwork) -> None:
        self.network = network

    def __call__(self, variables: Variables, obs: Array) -> Array:
        return self.network.apply(variables, obs, noise_key=None).q_values


def load_run(run_dir) -> tuple[TrainConfig, QNetwork, Variables]:
    """(config, network, online variables) of the latest policy saved in a run directory."""
    from pathlib import Path

    from agents.checkpoint import CheckpointError, load_latest

    run_dir = Path(run_dir)
    config_path = run_dir / CONFIG_FILE
    if not config_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a training run: no {CONFIG_FILE}")
    config = TrainConfig.from_json(config_path.read_text())
    env_params = config.env_params()
    network = make_network(config, env_params)
    obs = jnp.zeros((1,) + env_params.obs_shape, jnp.float32)
    template = dict(jax.eval_shape(network.init, jax.random.PRNGKey(0), obs))
    try:
        variables, _, _ = load_latest(run_dir / POLICY_DIR, template)
    except CheckpointError as error:
        raise FileNotFoundError(f"{run_dir} has no intact saved policy ({error})") from None
    return config, network, jax.tree.map(jnp.asarray, variables)


def policy_from_run(run_dir, name: str | None = None):
    """(Policy, EnvParams): the greedy (noise-off) Q-policy of a run, for `experiments.evaluate`.

    The Policy masks illegal actions (collision-free evaluation); the
    oscillation breaker is added by `experiments.evaluate.load_agent`.
    EnvParams is the run's *evaluation* env (centre start, collisions forbidden).
    """
    from pathlib import Path

    from agents.policies import q_policy

    config, network, variables = load_run(run_dir)
    policy = q_policy(GreedyQ(network), variables, name=name or Path(run_dir).name)
    return policy, config.eval_env_params()

