"""Exploration while training (paper section 4, eq. 30).

"entropy": eps = clip(theta(t) / H(s), 0, 1) with theta(t) = theta0 *
theta_final^(t / decay_steps): an agent on a well-explored map (little
entropy H left) explores more. "linear": eps_start -> eps_final over
decay_steps. "none": eps = 0. From `off_step` on, eps = 0 and (Rainbow, with
`noisy_acting_off`) the noisy layers act with their mean weights.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from agents.config import ExplorationConfig

Array = jax.Array


def exploration_on(config: ExplorationConfig, env_steps: Array) -> Array:
    """() bool: exploration (epsilon and, optionally, acting noise) still switched on."""
    if config.off_step is None:
        return jnp.ones((), bool)
    return env_steps < config.off_step


def theta(config: ExplorationConfig, theta0: float, env_steps: Array) -> Array:
    """theta(t) = theta0 * theta_final^(t / decay_steps): exponential decay."""
    progress = env_steps.astype(jnp.float32) / config.decay_steps
    return jnp.float32(theta0) * jnp.float32(config.theta_final) ** progress


def epsilon(config: ExplorationConfig, theta0: float, env_steps: Array, entropy: Array) -> Array:
    """Per-env exploration probability, the shape of `entropy` (H(s), nats); 0 once exploration is off."""
    if config.mode == "entropy":
        eps = theta(config, theta0, env_steps) / jnp.maximum(entropy, 1e-6)
    elif config.mode == "linear":
        frac = jnp.minimum(env_steps.astype(jnp.float32) / config.decay_steps, 1.0)
        eps = config.eps_start + frac * (config.eps_final - config.eps_start) + 0.0 * entropy
    else:
        eps = jnp.zeros_like(entropy)
    eps = jnp.clip(eps, 0.0, 1.0)
    return jnp.where(exploration_on(config, env_steps), eps, 0.0)


def act(key: Array, config: ExplorationConfig, theta0: float, q_fn: Callable[[Array | None], Array],
        noisy: bool, env_steps: Array, entropy: Array, num_actions: int,
        shard: tuple[Array, int] | None = None) -> tuple[Array, Array]:
    """Epsilon-greedy actions in Q for a batch of B envs: (actions (B,) int32, epsilons (B,)).

    q_fn(noise_key or None) -> (B, A) Q-values; with `noisy` (Rainbow) the
    noisy layers draw fresh noise while exploration is on. `shard` =
    (first, total): these B envs are envs first..first+B-1 of a batch of
    `total` split over devices; each gets the random numbers it would get in
    the whole batch on one device.
    """
    key_noise, key_explore, key_random = jax.random.split(key, 3)
    if noisy:
        noisy_on = exploration_on(config, env_steps) if config.noisy_acting_off else True
        q = jax.lax.cond(noisy_on, lambda: q_fn(key_noise), lambda: q_fn(None))
    else:
        q = q_fn(None)
    eps = epsilon(config, theta0, env_steps, entropy)
    num_envs = entropy.shape[0]
    first, total = (0, num_envs) if shard is None else shard
    mine = lambda values: values if shard is None else jax.lax.dynamic_slice_in_dim(values, first, num_envs)
    explore = mine(jax.random.uniform(key_explore, (total,))) < eps
    random_action = mine(jax.random.randint(key_random, (total,), 0, num_actions))
    return jnp.where(explore, random_action, jnp.argmax(q, axis=-1)).astype(jnp.int32), eps
