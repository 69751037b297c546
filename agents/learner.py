"""DDDQN and Rainbow for any `agents.envs.LearnerEnv`, composed top to bottom (paper sections 3-5).

    config = get_config("cpu")
    fns = make_train(config, make_env(config.env, train_maps))
    state = fns.init(jax.random.PRNGKey(0))           # TrainState (one seed)
    state, metrics = fns.chunk(state)                 # iterations_per_chunk env-batch steps
    states = fns.init_seeds(keys)                     # leading seed axis
    states, metrics = fns.chunk_seeds(states)         # the same chunk under vmap

One *iteration* acts in the `num_envs` envs at once (one network call,
epsilon-greedy / noisy, `agents.exploration`), steps them with auto-reset and
stores the step as one replay row (`agents.replay`). A *block* is
`iterations_per_update` iterations followed (once `learning_starts`
transitions are stored) by `updates_per_iteration` gradient updates, each on
a PER batch with n-step double-Q targets (`agents.losses`), new priorities,
and a target-net copy every `target_update_period` updates. A *chunk* is
`iterations_per_chunk` iterations: a host loop over jitted blocks, because
XLA:CPU runs convolution gradients 6-8x slower inside a while loop
(lax.scan / fori_loop) than at the top level. In the rank scheme the host
loop re-ranks the replay every `rank_every` updates.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from agents import exploration
from agents.config import OptimiserConfig, TrainConfig
from agents.envs import LearnerEnv
from agents.losses import priority_signal, q_learning_loss
from agents.networks import QNetwork, categorical_support, make_network
from agents.replay import Batch, Replay, make_replay

Array = jax.Array
Variables = dict[str, Any]


@struct.dataclass
class TrainState:
    variables: Variables  # online net: {"params", ["spectral"]}
    target_variables: Variables
    opt_state: Any
    env_state: Any  # (B,) batched env states
    replay: Replay
    key: Array  # PRNGKey (2,) uint32
    env_steps: Array  # () int32, transitions collected (all envs)
    updates: Array  # () int32, gradient updates done
    iteration: Array  # () int32
    episode_return: Array  # (B,) float32, running undiscounted return


class TrainFns(NamedTuple):
    """What `make_train` returns. All functions are jitted."""

    init: Callable[[Array], TrainState]
    chunk: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    rerank: Callable[[TrainState], TrainState]  # donated: rank-scheme re-rank (identity otherwise)
    init_seeds: Callable[[Array], TrainState]
    chunk_seeds: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    greedy_q: Callable[[Variables, Array], Array]  # (variables, obs (M, ...)) -> q (M, A), noise off
    network: QNetwork
    env: LearnerEnv
    sample: Callable[[Array, Replay, Array], Batch]  # (key, replay, beta) -> Batch (for tests / inspection)
    act_block: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]  # iterations, no updates
    train_block: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]  # iterations + updates

    def block(self, ts: TrainState, learning: bool) -> tuple[TrainState, dict[str, Array]]:
        return (self.train_block if learning else self.act_block)(ts)


def make_optimizer(config: OptimiserConfig, total_updates: int) -> optax.GradientTransformation:
    """Adam after global-norm clipping; the learning rate constant, or (`lr_final`) cosine-decayed to
    lr_final over `total_updates` and constant after."""
    lr = config.lr
    if config.lr_final is not None:
        lr = optax.cosine_decay_schedule(config.lr, total_updates, alpha=config.lr_final / config.lr)
    adam = optax.adam(lr, eps=config.adam_eps)
    if config.max_grad_norm is not None:
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)
    return adam


def make_train(config: TrainConfig, env: LearnerEnv) -> TrainFns:
    """Build the jitted init / block / chunk functions of `config` on `env`."""
    schedule, optimiser, net_config = config.schedule, config.optimiser, config.network
    num_envs = schedule.num_envs
    network = make_network(net_config, env.num_actions, config.env.network_env_params())
    optimizer = make_optimizer(optimiser, schedule.total_updates)
    replay_fns = make_replay(config, env)
    support = categorical_support(net_config.num_atoms, net_config.v_min, net_config.v_max)
    theta0 = env.initial_entropy if config.exploration.theta0 is None else config.exploration.theta0
    rank_mode = config.replay.scheme == "rank"

    def q_out(variables: Variables, obs: Array, noise_key: Array | None, **kwargs):
        return network.apply(variables, obs, noise_key=noise_key, **kwargs)

    def init(key: Array) -> TrainState:
        key, key_net, key_env = jax.random.split(key, 3)
        obs, env_state = jax.vmap(env.reset)(jax.random.split(key_env, num_envs))
        if schedule.stagger_starts:  # the first episodes are cut (truncated) after 1..max_steps steps
            elapsed = jax.random.randint(jax.random.fold_in(key_env, 1), (num_envs,), 0, env.max_steps)
            env_state = env_state.replace(step=elapsed.astype(env_state.step.dtype))
        variables = dict(network.init(key_net, obs[:1]))
        return TrainState(
            variables=variables,
            target_variables=jax.tree.map(jnp.copy, variables),
            opt_state=optimizer.init(variables["params"]),
            env_state=env_state,
            replay=replay_fns.init(),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((num_envs,), jnp.float32),
        )

    # ---- one iteration: act, step, store --------------------------------------------------
    def iteration(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        key, key_act, key_step = jax.random.split(ts.key, 3)
        obs = jax.vmap(env.observe)(ts.env_state)
        action, eps = exploration.act(
            key_act, config.exploration, theta0, lambda k: q_out(ts.variables, obs, k).q_values, net_config.rainbow,
            ts.env_steps, jax.vmap(env.entropy)(ts.env_state), env.num_actions)
        _, next_env, reward, terminated, truncated, info = jax.vmap(env.step)(
            jax.random.split(key_step, num_envs), ts.env_state, action)
        replay = replay_fns.store(ts.replay, ts.env_state, reward, terminated, truncated, info)
        done = terminated | truncated
        episode_return = ts.episode_return + reward
        at_end = lambda values: jnp.sum(jnp.where(done, values, 0))
        metrics = dict(
            episodes=jnp.sum(done),
            **{name: at_end(info[name]) for name in env.episode_metrics},
            episode_return=jnp.sum(jnp.where(done, episode_return, 0.0)),
            collisions=jnp.sum(info["collision"]),
            epsilon=jnp.mean(eps),
            reward=jnp.mean(reward),
        )
        ts = ts.replace(env_state=next_env, replay=replay, key=key, env_steps=ts.env_steps + num_envs,
                        iteration=ts.iteration + 1, episode_return=jnp.where(done, 0.0, episode_return))
        return ts, metrics

    # ---- one gradient update ------------------------------------------------------------------
    has_spectral = "spectral" in jax.eval_shape(init, jax.random.PRNGKey(0)).variables

    def loss_fn(params, variables: Variables, target_variables: Variables, batch: Batch, keys: Array):
        variables = {**variables, "params": params}
        k_online, k_next, k_target = keys if net_config.rainbow else (None, None, None)
        if has_spectral:
            out, new_state = q_out(variables, batch.obs, k_online, update_spectral=True, mutable=["spectral"])
        else:
            out, new_state = q_out(variables, batch.obs, k_online), {}
        next_online = q_out(jax.lax.stop_gradient(variables), batch.next_obs, k_next).q_values
        next_target = q_out(target_variables, batch.next_obs, k_target)
        loss, aux = q_learning_loss(out, next_online, next_target, batch, support, net_config.rainbow,
                                    optimiser.huber_delta)
        return loss, (dict(new_state), *aux)

    def update(carry, key: Array, env_steps: Array):
        """One gradient update on carry = (variables, target_variables, opt_state, updates, replay)."""
        variables, target_variables, opt_state, updates, replay = carry
        key_sample, key_noise = jax.random.split(key)
        frac = jnp.minimum(env_steps.astype(jnp.float32) / schedule.total_env_steps, 1.0)  # beta annealing
        beta = config.replay.beta0 + (1.0 - config.replay.beta0) * frac
        batch = replay_fns.sample(key_sample, replay, beta)
        grads, (new_state, q_sa, td, item_loss) = jax.grad(loss_fn, has_aux=True)(
            variables["params"], variables, target_variables, batch, jax.random.split(key_noise, 3))
        loss_value = jnp.sum(batch.weight * item_loss) / config.replay.batch_size
        param_updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        variables = {**variables, **new_state, "params": optax.apply_updates(variables["params"], param_updates)}
        replay = replay_fns.update(replay, batch, priority_signal(config.replay.priority, td, q_sa, item_loss,
                                                                   config.replay.q_floor))
        updates = updates + 1
        copy = (updates % optimiser.target_update_period) == 0
        target_variables = jax.tree.map(lambda t, o: jnp.where(copy, o, t), target_variables, variables)
        q_mean = jnp.sum(batch.weight * q_sa) / jnp.maximum(jnp.sum(batch.weight), 1e-6)
        return (variables, target_variables, opt_state, updates, replay), dict(loss=loss_value, q=q_mean)

    def learn(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """`updates_per_iteration` gradient updates (Python-unrolled, see the module docstring)."""
        key, key_learn = jax.random.split(ts.key)
        carry = (ts.variables, ts.target_variables, ts.opt_state, ts.updates, ts.replay)
        stats = []
        for key_update in jax.random.split(key_learn, schedule.updates_per_iteration):
            carry, info = update(carry, key_update, ts.env_steps)
            stats.append(info)
        variables, target_variables, opt_state, updates, replay = carry
        ts = ts.replace(variables=variables, target_variables=target_variables, opt_state=opt_state,
                        updates=updates, key=key, replay=replay)
        stats = jax.tree.map(lambda *x: jnp.mean(jnp.stack(x)), *stats)
        return ts, stats | {"n_updates": jnp.int32(schedule.updates_per_iteration)}

    # ---- one block: iterations_per_update iterations, then the updates ----------------------
    def block(ts: TrainState, learning: bool) -> tuple[TrainState, dict[str, Array]]:
        """Metrics: (iterations_per_update,) per-iteration values plus scalars loss, q, n_updates."""
        stats = []
        for _ in range(schedule.iterations_per_update):
            ts, info = iteration(ts)
            stats.append(info)
        metrics = jax.tree.map(lambda *x: jnp.stack(x), *stats)
        if learning:
            ts, learn_stats = learn(ts)
        else:
            learn_stats = dict(loss=jnp.float32(0.0), q=jnp.float32(0.0), n_updates=jnp.int32(0))
        return ts, metrics | learn_stats

    def rerank(ts: TrainState) -> TrainState:
        return ts.replace(replay=replay_fns.rerank(ts.replay))

    jit_block = lambda learning, seeds: jax.jit(
        (jax.vmap if seeds else (lambda f: f))(functools.partial(block, learning=learning)), donate_argnums=0)
    blocks = {(learning, seeds): jit_block(learning, seeds) for learning in (False, True) for seeds in (False, True)}
    reranks = {False: jax.jit(rerank, donate_argnums=0), True: jax.jit(jax.vmap(rerank), donate_argnums=0)}

    def run_chunk(ts: TrainState, seeds: bool) -> tuple[TrainState, dict[str, Array]]:
        """`iterations_per_chunk` iterations: a host loop over jitted blocks (the state stays on device).

        Metrics have a trailing (iterations_per_chunk,) axis (after a seed axis
        when `seeds`); loss, q are repeated over their block's iterations,
        n_updates is counted on its first. Rank scheme: a re-rank before every
        learning block whose updates include a multiple of `rank_every`
        (counted on the host: all seeds do the same number of updates).
        """
        k, per_block = schedule.iterations_per_update, schedule.updates_per_iteration
        start, updates = jax.device_get((ts.iteration, ts.updates))
        start, updates = (int(start[0]), int(updates[0])) if seeds else (int(start), int(updates))
        collected = []
        for first in range(start, start + schedule.iterations_per_chunk, k):
            ready = min(first + k, config.buffer_rows) * num_envs >= schedule.learning_starts
            last = updates + per_block - 1  # this block's updates: [updates, last]
            if ready and rank_mode and last // config.replay.rank_every != (updates - 1) // config.replay.rank_every:
                ts = reranks[seeds](ts)
            ts, info = blocks[ready, seeds](ts)
            updates += per_block if ready else 0
            collected.append(info)

        def gather(name, *values):
            if name in ("loss", "q"):  # one value per block -> repeated over its iterations
                return jnp.repeat(jnp.stack(values, axis=-1), k, axis=-1)
            if name == "n_updates":  # counted on the block's first iteration
                v = jnp.stack(values, axis=-1)[..., None]
                v = jnp.pad(v, [(0, 0)] * (v.ndim - 1) + [(0, k - 1)])
                return v.reshape(v.shape[:-2] + (-1,))
            return jnp.concatenate(values, axis=-1)

        return ts, {name: gather(name, *[c[name] for c in collected]) for name in collected[0]}

    return TrainFns(
        init=jax.jit(init),
        rerank=reranks[False],
        chunk=functools.partial(run_chunk, seeds=False),
        init_seeds=jax.jit(jax.vmap(init)),
        chunk_seeds=functools.partial(run_chunk, seeds=True),
        greedy_q=jax.jit(lambda variables, obs: q_out(variables, obs, None).q_values),
        network=network,
        env=env,
        sample=jax.jit(replay_fns.sample),
        act_block=blocks[False, False],
        train_block=blocks[True, False],
    )


def summarize_chunk(metrics: dict[str, Array], episode_metrics: tuple[str, ...]) -> dict[str, float]:
    """Reduce a chunk's stacked per-iteration metrics (host side) to scalars.

    `episode_metrics` (the env's) and episode_return are means over the episodes that ended.
    """
    m = {k: np.asarray(v) for k, v in metrics.items()}
    episodes = float(m["episodes"].sum())
    learned = m["n_updates"] > 0
    out = dict(
        episodes=episodes,
        collisions_per_step=float(m["collisions"].mean()),
        epsilon=float(m["epsilon"].mean()),
        reward_per_step=float(m["reward"].mean()),
        updates_in_chunk=float(m["n_updates"].sum()),
        loss=float(m["loss"][learned].mean()) if learned.any() else math.nan,
        q=float(m["q"][learned].mean()) if learned.any() else math.nan,
    )
    for name in (*episode_metrics, "episode_return"):
        out[name] = float(m[name].sum() / episodes) if episodes else math.nan
    return out
