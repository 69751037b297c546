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

On an accelerator that reason does not hold: there (`make_train(scan=...)`)
a chunk whose blocks all learn is one jitted lax.scan.

Data parallel (`schedule.devices` = D > 1, `agents.devices`): each device
steps, acts in and stores its num_envs / D envs (with the random numbers
they get on one device), holds their replay columns and samples
batch_size / D items from them; the gradients are averaged over devices, so
the parameters, optimiser state and counters stay replicated. One device is
the one-device learner unchanged.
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
from agents.demos import learner_envs, make_demos
from agents.devices import DataParallel, replicated_value, to_host
from agents.envs import LearnerEnv
from agents.losses import priority_signal, q_learning_loss
from agents.networks import QNetwork, categorical_support, make_network
from agents.replay import Batch, Replay, make_replay
from mapping_jax.parallel import ENV_AXIS, env_mesh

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
    demo_carry: Any = None  # the expert's per-episode carry of the demo envs (`agents.demos`); None without
    average_params: Any = None  # optimiser.policy_ema: the moving average of variables["params"]; None without


def policy_variables(ts: TrainState) -> Variables:
    """The variables validation and the saved policy use: the online ones, with their parameters replaced
    by the moving average when `optimiser.policy_ema` is on."""
    if ts.average_params is None:
        return ts.variables
    return {**ts.variables, "params": ts.average_params}


class TrainFns(NamedTuple):
    """What `make_train` returns. All functions are jitted (on `schedule.devices` devices)."""

    init: Callable[[Array], TrainState]
    chunk: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    rerank: Callable[[TrainState], TrainState]  # donated: rank-scheme re-rank (identity otherwise)
    init_seeds: Callable[[Array], TrainState]
    chunk_seeds: Callable[[TrainState], tuple[TrainState, dict[str, Array]]]
    greedy_q: Callable[[Variables, Array], Array]  # (variables, obs (M, ...)) -> q (M, A), noise off
    network: QNetwork
    env: LearnerEnv
    sample: Callable[[Array, Replay, Array], Batch]  # (key, replay, beta) -> Batch (for tests / inspection)
    gradient_step: Callable[..., tuple]  # (variables, target, opt_state, updates, batch, key) -> (those four, (signal, stats))
    put: Callable[[Any], TrainState]  # a host copy of a TrainState (a checkpoint) -> on the learner's devices
    get: Callable[[Any], Any]  # learner arrays (a TrainState, metrics) -> a whole host (NumPy) copy on every process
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


Sampler = Callable[[Array, Any, Array], Batch]  # (key, replay, beta) -> Batch


def with_mirrors(sample: Sampler, env: LearnerEnv) -> Sampler:
    """`sample(key, replay, beta)` whose batches have each transition mapped by a random symmetry of the env
    (`LearnerEnv.mirror`, drawn from a key of its own: the sampled items are those of `sample`)."""
    def mirrored(key: Array, replay: Any, beta: Array) -> Batch:
        batch = sample(key, replay, beta)
        obs, action, next_obs = env.mirror(jax.random.fold_in(key, 1), batch.obs, batch.action, batch.next_obs)
        return batch._replace(obs=obs, action=action, next_obs=next_obs)

    return mirrored


def make_train(config: TrainConfig, env: LearnerEnv, scan: bool | None = None,
               compiler_options: dict[str, Any] | None = None) -> TrainFns:
    """Build the jitted init / block / chunk functions of `config` on `env`.

    `scan`: run a chunk's learning blocks as one lax.scan instead of a host
    loop; default: on accelerators, not on the CPU (module docstring).
    `compiler_options`: XLA options (`jax.jit`'s) for the programs a run
    repeats: init, the blocks, the chunk's scan and the re-rank, e.g.
    {"xla_backend_optimization_level": 1} where XLA_FLAGS asks for less
    optimisation elsewhere (the test suite, tests/conftest.py).
    """
    schedule, optimiser, net_config = config.schedule, config.optimiser, config.network
    unmirrored = [switch for switch, on, part in (("replay.mirror", config.replay.mirror, env.mirror),
                                                  ("exploration.mirrored", config.exploration.mirrored, env.mirror_q))
                  if on and part is None]
    if unmirrored:
        verb = "need" if len(unmirrored) > 1 else "needs"
        raise ValueError(f"{' and '.join(unmirrored)} {verb} the env's mirrors (LearnerEnv.mirror, mirror_q); this env "
                         "has none (the mapping env has them for the planar action sets)")
    num_envs, devices = schedule.num_envs, schedule.devices
    sharded = devices > 1
    local_envs = num_envs // devices  # envs per device
    if sharded and jax.device_count() < devices:
        raise ValueError(f"schedule.devices={devices} but JAX sees {jax.device_count()} device(s); on the CPU, "
                         "`experiments.train` asks for them (or set jax_num_cpu_devices before JAX starts)")
    network = make_network(net_config, env.num_actions, config.env.network_env_params())
    optimizer = make_optimizer(optimiser, schedule.total_updates)
    replay_fns = make_replay(config, env)
    sample_batch = with_mirrors(replay_fns.sample, env) if config.replay.mirror else replay_fns.sample
    support = categorical_support(net_config.num_atoms, net_config.v_min, net_config.v_max)
    theta0 = env.initial_entropy if config.exploration.theta0 is None else config.exploration.theta0
    rank_mode = config.replay.scheme == "rank"
    demos = make_demos(env, config.exploration)  # None unless exploration.demo_envs > 0
    counted = learner_envs(local_envs, demos)  # the envs whose episodes the training log reports (demos: 1 device)

    def q_out(variables: Variables, obs: Array, noise_key: Array | None, **kwargs):
        return network.apply(variables, obs, noise_key=noise_key, **kwargs)

    # Over devices (identities on one device): reductions, and this device's part of a whole-batch array.
    psum = (lambda x: jax.lax.psum(x, ENV_AXIS)) if sharded else (lambda x: x)
    pmean = (lambda x: jax.lax.pmean(x, ENV_AXIS)) if sharded else (lambda x: x)
    first_env = lambda: jax.lax.axis_index(ENV_AXIS) * local_envs
    mine = (lambda x: jax.lax.dynamic_slice_in_dim(x, first_env(), local_envs)) if sharded else (lambda x: x)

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
            demo_carry=None if demos is None else demos.init(env_state),
            average_params=None if optimiser.policy_ema is None else jax.tree.map(jnp.copy, variables["params"]),
        )

    # ---- one iteration: act, step, store --------------------------------------------------
    def iteration(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        key, key_act, key_step = jax.random.split(ts.key, 3)
        obs = jax.vmap(env.observe)(ts.env_state)
        q_of = lambda k: lambda o: q_out(ts.variables, o, k).q_values  # noise key -> (obs -> Q)
        q_fn = (lambda k: env.mirror_q(q_of(k))(obs)) if config.exploration.mirrored else (lambda k: q_of(k)(obs))
        action, eps = exploration.act(
            key_act, config.exploration, theta0, q_fn, net_config.rainbow,
            ts.env_steps, jax.vmap(env.entropy)(ts.env_state), env.num_actions,
            shard=(first_env(), num_envs) if sharded else None)
        if demos is not None:  # the first envs act by the expert (a key of their own: the others' stay as they were)
            action = demos.act(jax.random.fold_in(key_act, 1), ts.env_state, ts.demo_carry, action)
        _, next_env, reward, terminated, truncated, info = jax.vmap(env.step)(
            mine(jax.random.split(key_step, num_envs)), ts.env_state, action)
        replay = replay_fns.store(ts.replay, ts.env_state, reward, terminated, truncated, info)
        done = terminated | truncated
        episode_return = ts.episode_return + reward
        at_end = lambda values: psum(jnp.sum(jnp.where(done & counted, values, 0)))
        metrics = dict(
            episodes=psum(jnp.sum(done & counted)),
            **{name: at_end(info[name]) for name in env.episode_metrics},
            episode_return=at_end(episode_return),
            collisions=psum(jnp.sum(info["collision"])),
            epsilon=pmean(jnp.mean(eps)),
            reward=pmean(jnp.mean(reward)),
        )
        ts = ts.replace(env_state=next_env, replay=replay, key=key, env_steps=ts.env_steps + num_envs,
                        iteration=ts.iteration + 1, episode_return=jnp.where(done, 0.0, episode_return),
                        demo_carry=None if demos is None else demos.refresh(ts.demo_carry, next_env, done))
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

    def gradient_step(variables, target_variables, opt_state, updates, batch: Batch, key_noise: Array):
        """One Adam step on a batch (this device's part of it; gradients averaged over devices).

        Returns ((variables, target_variables, opt_state, updates), (priority signal (M,), stats)).
        """
        grads, (new_state, q_sa, td, item_loss) = jax.grad(loss_fn, has_aux=True)(
            variables["params"], variables, target_variables, batch, jax.random.split(key_noise, 3))
        if sharded:  # shard_map's autodiff has summed the replicated params' gradient over devices: the mean
            grads = jax.tree.map(lambda g: g / devices, grads)
        loss_value = psum(jnp.sum(batch.weight * item_loss)) / config.replay.batch_size
        param_updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        variables = {**variables, **new_state, "params": optax.apply_updates(variables["params"], param_updates)}
        updates = updates + 1
        copy = (updates % optimiser.target_update_period) == 0
        target_variables = jax.tree.map(lambda t, o: jnp.where(copy, o, t), target_variables, variables)
        q_mean = psum(jnp.sum(batch.weight * q_sa)) / jnp.maximum(psum(jnp.sum(batch.weight)), 1e-6)
        signal = priority_signal(config.replay.priority, td, q_sa, item_loss, config.replay.q_floor)
        return (variables, target_variables, opt_state, updates), (signal, dict(loss=loss_value, q=q_mean))

    def update(carry, key: Array, env_steps: Array):
        """One gradient update on carry = (variables, target_variables, opt_state, updates, replay)."""
        *learner, replay = carry
        key_sample, key_noise = jax.random.split(key)
        if sharded:  # each device samples its own columns
            key_sample = jax.random.fold_in(key_sample, jax.lax.axis_index(ENV_AXIS))
        frac = jnp.minimum(env_steps.astype(jnp.float32) / schedule.total_env_steps, 1.0)  # beta annealing
        beta = config.replay.beta0 + (1.0 - config.replay.beta0) * frac
        batch = sample_batch(key_sample, replay, beta)
        learner, (signal, stats) = gradient_step(*learner, batch, key_noise)
        return (*learner, replay_fns.update(replay, batch, signal)), stats

    def learn(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """`updates_per_iteration` gradient updates (Python-unrolled, see the module docstring)."""
        key, key_learn = jax.random.split(ts.key)
        carry = (ts.variables, ts.target_variables, ts.opt_state, ts.updates, ts.replay)
        stats = []
        for key_update in jax.random.split(key_learn, schedule.updates_per_iteration):
            carry, info = update(carry, key_update, ts.env_steps)
            stats.append(info)
        variables, target_variables, opt_state, updates, replay = carry
        average = ts.average_params
        if average is not None:  # once per block, by the decay of its updates_per_iteration updates
            keep = optimiser.policy_ema ** schedule.updates_per_iteration
            average = jax.tree.map(lambda a, p: keep * a + (1.0 - keep) * p, average, variables["params"])
        ts = ts.replace(variables=variables, target_variables=target_variables, opt_state=opt_state,
                        updates=updates, key=key, replay=replay, average_params=average)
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

    k, per_block = schedule.iterations_per_update, schedule.updates_per_iteration

    def crosses_rank(updates):
        """Whether a learning block starting at `updates` does an update whose count is a multiple of rank_every."""
        every = config.replay.rank_every
        return (updates + per_block - 1) // every != (updates - 1) // every

    def scan_chunk(ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """A whole chunk of learning blocks as one lax.scan (for accelerators, see the module docstring)."""
        def body(ts, _):
            if rank_mode:
                ts = jax.lax.cond(crosses_rank(ts.updates), rerank, lambda t: t, ts)
            return block(ts, learning=True)

        return jax.lax.scan(body, ts, None, length=schedule.iterations_per_chunk // k)

    if scan is None:
        scan = jax.default_backend() != "cpu"
    jit = functools.partial(jax.jit, compiler_options=compiler_options)
    state_fns = dict(act=functools.partial(block, learning=False), train=functools.partial(block, learning=True),
                     scan=scan_chunk)
    if sharded:
        dp = DataParallel(env_mesh(devices), TrainState, init, compiler_options)
        jitted = {name: dp.state_fn(fn) for name, fn in state_fns.items()} | {"rerank": dp.state_fn(rerank, False)}
        init_fn, put, sample, step = dp.init, dp.put, dp.sample(sample_batch), dp.gradient_step(gradient_step)
        no_seeds = lambda *_: _raise(ValueError("vmapped seeds need schedule.devices=1"))
        vmapped = dict(act=no_seeds, train=no_seeds, rerank=no_seeds, init=no_seeds)
    else:
        jitted = {name: jit(fn, donate_argnums=0) for name, fn in (state_fns | {"rerank": rerank}).items()}
        init_fn, put, sample, step = jit(init), jax.device_put, jax.jit(sample_batch), jax.jit(gradient_step)
        vmapped = {name: jit(jax.vmap(fn), donate_argnums=0) for name, fn in
                   dict(act=state_fns["act"], train=state_fns["train"], rerank=rerank).items()}
        vmapped["init"] = jit(jax.vmap(init))

    def run_chunk(ts: TrainState, seeds: bool) -> tuple[TrainState, dict[str, Array]]:
        """`iterations_per_chunk` iterations: a host loop over jitted blocks (the state stays on device),
        or, with `scan` once every block of the chunk learns, one jitted lax.scan over them.

        Metrics have a trailing (iterations_per_chunk,) axis (after a seed axis
        when `seeds`); loss, q are repeated over their block's iterations,
        n_updates is counted on its first. Rank scheme: a re-rank before every
        learning block whose updates include a multiple of `rank_every`
        (counted on the host: all seeds do the same number of updates).
        """
        fns = vmapped if seeds else jitted
        start, updates = replicated_value(ts.iteration), replicated_value(ts.updates)
        start, updates = (int(start[0]), int(updates[0])) if seeds else (int(start), int(updates))
        ready = lambda first: min(first + k, config.buffer_rows) * num_envs >= schedule.learning_starts
        if scan and not seeds and ready(start):
            ts, stacked = jitted["scan"](ts)  # leaves (blocks, k) per iteration, (blocks,) per block
        else:
            collected = []
            for first in range(start, start + schedule.iterations_per_chunk, k):
                if ready(first) and rank_mode and crosses_rank(updates):
                    ts = fns["rerank"](ts)
                ts, info = fns["train" if ready(first) else "act"](ts)
                updates += per_block if ready(first) else 0
                collected.append(info)
            per_block_value = lambda name: name in ("loss", "q", "n_updates")
            stacked = {name: jnp.stack([c[name] for c in collected], axis=-1 if per_block_value(name) else -2)
                       for name in collected[0]}

        def gather(name, v):  # v (..., blocks, k) per iteration, (..., blocks) per block
            if name in ("loss", "q"):  # one value per block -> repeated over its iterations
                return jnp.repeat(v, k, axis=-1)
            if name == "n_updates":  # counted on the block's first iteration
                v = jnp.pad(v[..., None], [(0, 0)] * v.ndim + [(0, k - 1)])
            return v.reshape(v.shape[:-2] + (-1,))

        return ts, {name: gather(name, v) for name, v in stacked.items()}

    return TrainFns(
        init=init_fn,
        rerank=jitted["rerank"],
        chunk=functools.partial(run_chunk, seeds=False),
        init_seeds=vmapped["init"],
        chunk_seeds=functools.partial(run_chunk, seeds=True),
        greedy_q=jax.jit(lambda variables, obs: q_out(variables, obs, None).q_values),
        network=network,
        env=env,
        sample=sample,
        gradient_step=step,
        put=put,
        get=to_host,
        act_block=jitted["act"],
        train_block=jitted["train"],
    )


def _raise(error: Exception):
    raise error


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
