"""Demonstrations: the first few training envs act by a non-learned expert instead of the network.

    demos = make_demos(env, config.exploration)        # None when exploration.demo_envs = 0
    carry = demos.init(env_state)                      # the expert's per-episode carry, first k envs
    action = demos.act(key, env_state, carry, action)  # their actions replaced by the expert's
    carry = demos.refresh(carry, next_env_state, done) # anew for an episode that just began

The expert's transitions go to the same replay as the learner's (DQfD-like
data, without its supervised loss): the Q-learner sees what a good
behaviour policy finds, from the same observations. The expert may read the
env's state (the mapping env's is `agents.planner`, which reads the height
map, the belief, L, D and the pose, never the litter); the learned policy
still acts from its observation and legal-action mask only. Episode metrics
of the training log count the learner's envs only (`learner_envs`).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from agents.config import ExplorationConfig

Array = jax.Array


class Expert(NamedTuple):
    """A non-learned behaviour policy of one env (pure, unbatched).

    init(state) -> carry: what it computes once per episode.
    act(key, state, carry) -> () int32 action, a legal one.
    """

    init: Callable[[Any], Any]
    act: Callable[[Array, Any, Any], Array]


class Demos(NamedTuple):
    """The first `num_envs` envs of a batch acting by `expert` (functions over the whole batch)."""

    num_envs: int
    init: Callable[[Any], Any]
    act: Callable[[Array, Any, Any, Array], Array]
    refresh: Callable[[Any, Any, Array], Any]


def _first(tree: Any, k: int) -> Any:
    return jax.tree.map(lambda a: a[:k], tree)


def make_demos(env, config: ExplorationConfig) -> Demos | None:
    """`Demos` of `config.demo_envs` envs by `env.expert(config.demo_horizon)`; None when demo_envs = 0.

    ValueError if the env has no expert.
    """
    k = config.demo_envs
    if k == 0:
        return None
    if env.expert is None:
        raise ValueError("exploration.demo_envs needs an env with an expert (the mapping env's planner)")
    expert = env.expert(config.demo_horizon)

    def init(env_state: Any) -> Any:
        return jax.vmap(expert.init)(_first(env_state, k))

    def act(key: Array, env_state: Any, carry: Any, action: Array) -> Array:
        """(B,) actions with the first k replaced by the expert's."""
        chosen = jax.vmap(expert.act)(jax.random.split(key, k), _first(env_state, k), carry)
        return action.at[:k].set(chosen.astype(action.dtype))

    def refresh(carry: Any, env_state: Any, done: Array) -> Any:
        """The carry of each of the first k envs whose episode ended (`done` (B,)): computed for its new one."""
        ended = done[:k]

        def recompute():
            new = init(env_state)
            return jax.tree.map(lambda n, o: jnp.where(ended.reshape((k,) + (1,) * (n.ndim - 1)), n, o), new, carry)

        return jax.lax.cond(jnp.any(ended), recompute, lambda: carry)

    return Demos(num_envs=k, init=init, act=act, refresh=refresh)


def learner_envs(num_envs: int, demos: Demos | None) -> Array:
    """(B,) bool: the envs the network acts in."""
    return jnp.arange(num_envs) >= (0 if demos is None else demos.num_envs)
