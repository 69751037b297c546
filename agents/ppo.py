"""Actor-critic networks for the PPO baseline, and their adapter to the evaluation protocol.

The modules have the method names rejax's PPO calls (`rejax.networks.DiscretePolicy`
and `VNetwork`), so `experiments.train_ppo` swaps them into `rejax.PPO`, but
nothing here imports rejax:

    actor = Actor(n_actions=8, torso="cnn")
    action, log_prob, entropy = actor.apply(p, obs, key)      # obs (B, X + 2, Y + 2, 5)
    log_prob, entropy = actor.apply(p, obs, action, method="log_prob_entropy")
    value = Critic(torso="cnn").apply(q, obs)                  # (B,)

Torsos: "mlp" is rejax's default (flatten, two swish layers of 64), what a
gymnax user gets without choosing; "cnn" is three 3x3 convolutions (16, 32,
32 channels, strides 1, 2, 2: 34 x 34 -> 9 x 9 on the large preset) and a
dense layer of 256, the usual choice for a map-shaped observation.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Literal

import chex
import jax
import jax.numpy as jnp
from flax import linen as nn

from agents.policies import Policy, no_carry
from mapping_jax.env import legal_action_mask

TorsoName = Literal["mlp", "cnn"]
TORSOS = ("mlp", "cnn")


class Torso(nn.Module):
    """(B, H, W, C) observations -> (B, F) features, "mlp" (F = 64) or "cnn" (F = 256)."""

    kind: TorsoName = "mlp"

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        if self.kind == "mlp":
            x = obs.reshape((obs.shape[0], -1))
            for size in (64, 64):
                x = nn.swish(nn.Dense(size)(x))
            return x
        if self.kind == "cnn":
            x = obs
            for channels, stride in ((16, 1), (32, 2), (32, 2)):
                x = nn.relu(nn.Conv(channels, (3, 3), strides=stride)(x))
            return nn.relu(nn.Dense(256)(x.reshape((x.shape[0], -1))))
        raise ValueError(f"torso must be one of {TORSOS}, got {self.kind!r}")


def categorical_log_prob_entropy(logits: chex.Array, action: chex.Array) -> tuple[chex.Array, chex.Array]:
    """log pi(action) (B,) and the entropy (B,) (nats) of the categorical with these logits (B, A)."""
    log_p = jax.nn.log_softmax(logits)
    entropy = -jnp.sum(jnp.exp(log_p) * log_p, axis=-1)
    return jnp.take_along_axis(log_p, action[:, None].astype(jnp.int32), axis=-1)[:, 0], entropy


class Actor(nn.Module):
    """Categorical policy over `n_actions`: torso, then a dense layer of logits."""

    n_actions: int
    torso: TorsoName = "mlp"

    def setup(self) -> None:
        self.features = Torso(self.torso)
        self.head = nn.Dense(self.n_actions)

    def logits(self, obs: chex.Array) -> chex.Array:
        """(B, A) logits."""
        return self.head(self.features(obs))

    def __call__(self, obs: chex.Array, rng: chex.PRNGKey):
        """A sampled action (B,), its log-probability (B,) and the entropy (B,)."""
        logits = self.logits(obs)
        action = jax.random.categorical(rng, logits)
        return (action, *categorical_log_prob_entropy(logits, action))

    def act(self, obs: chex.Array, rng: chex.PRNGKey) -> chex.Array:
        return self(obs, rng)[0]

    def log_prob_entropy(self, obs: chex.Array, action: chex.Array):
        return categorical_log_prob_entropy(self.logits(obs), action)

    def action_log_prob(self, obs: chex.Array, rng: chex.PRNGKey):
        action, log_prob, _ = self(obs, rng)
        return action, log_prob


class Critic(nn.Module):
    """State value: torso, then one linear output. (B, ...) -> (B,)."""

    torso: TorsoName = "mlp"

    @nn.compact
    def __call__(self, obs: chex.Array) -> chex.Array:
        return nn.Dense(1)(Torso(self.torso)(obs))[:, 0]


# ---------------------------------------------------------------------------
# The trained actor as an evaluation policy
# ---------------------------------------------------------------------------


def legal_logits(logits: chex.Array, legal: chex.Array) -> chex.Array:
    """(A,) logits with the illegal actions at -inf (unchanged if none is legal)."""
    return jnp.where(jnp.any(legal), jnp.where(legal, logits, -jnp.inf), logits)


def _actor_act(actor: Actor, greedy: bool, network_params, key, obs, state, carry, params):
    logits = legal_logits(actor.apply(network_params, obs[None], method=Actor.logits)[0], legal_action_mask(state, params))
    action = jnp.argmax(logits) if greedy else jax.random.categorical(key, logits)
    return action.astype(jnp.int32), carry


@functools.lru_cache(maxsize=64)
def _actor_act_for(actor: Actor, greedy: bool) -> Callable:
    """One bound `_actor_act` per (actor, greedy), so equal policies have equal tree structure."""
    return functools.partial(_actor_act, actor, greedy)


def actor_policy(actor: Actor, network_params: Any, greedy: bool = False, name: str = "ppo") -> Policy:
    """The actor as a collision-free `Policy` starting at the map centre.

    It samples from the policy's distribution restricted to the legal actions
    (greedy=False, how PPO acts while it trains) or takes the most probable
    legal action (greedy=True). The weights are leaves of `policy.act`, so new
    weights of the same shapes do not recompile an evaluation.
    """
    act = jax.tree_util.Partial(_actor_act_for(actor, greedy), network_params)
    return Policy(init=no_carry, act=act, start="centre", name=name)
