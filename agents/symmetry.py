"""The mapping env's mirror symmetries: Q-values averaged over the map's flips, and mirrored replay.

Mirroring the map in x, in y or in both carries the mapping env onto itself
for the planar action sets (the attitude stays the identity): the sonar's
beams and rays are symmetric about both axes (K beams at k~ s and L rays at
l~ delta, k~ and l~ symmetric about 0, symmetric ray accuracies), the litter
prior depends on depth only, and the training maps are drawn in all 8
dihedral orientations. Quarter turns are not symmetries: the K beams fan
wide about one axis, the L rays narrow about the other.

So the optimal Q satisfies Q(g s, g a) = Q(s, a) for each mirror g; a
learned Q does so only approximately. Two uses:

* `MirroredQ`, acting (`agents.config.NetworkConfig.mirror_acting`; in the
  training envs too with `ExplorationConfig.mirrored`): the four estimates
  averaged, a test-time ensemble that costs one batch of 4 M observations per
  call and no training,

      Q_mirror(s, a) = 1/4 sum_g Q(g s, g a);

* `mirror_transitions`, learning (`agents.config.ReplayConfig.mirror`): each
  sampled transition mapped by a random mirror, so that every stored one
  stands for four.

Everything is read from the observation, so a policy acting on Q_mirror
still acts from its observation and legal-action mask only.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax.dynamics import action_table_numpy

Array = jax.Array
MIRRORS = ((False, False), (True, False), (False, True), (True, True))  # (flip x, flip y): identity first
PLANAR = ("planar4", "planar8")  # the action sets whose moves keep the attitude the identity


def mirror_observation(obs: Array, g) -> Array:
    """(M, X+2, Y+2, 5) observations -> the observations of the mirrored states (planar action sets).

    g: () or (M,) int, each observation's mirror as an index into `MIRRORS`.
    Height, belief, entropy and position channels are flipped with the map
    (the padding ring flips onto itself); the rotation channel is rebuilt
    (`_identity_attitude`).
    """
    g = jnp.broadcast_to(jnp.asarray(g), obs.shape[:1])[:, None, None, None]
    maps = obs[..., :4]
    maps = jnp.where(g % 2 == 1, jnp.flip(maps, axis=1), maps)  # MIRRORS[g][0]: flip x
    mirrored = _identity_attitude(jnp.where(g >= 2, jnp.flip(maps, axis=2), maps))  # MIRRORS[g][1]: flip y
    # Computed once, into a buffer of its own: left to fuse, XLA recomputed the flips inside each of the network's
    # consumers of the observation (`cpu_mirror`'s learning block took 1.11x as long, `MirroredQ` 1.3x, on the
    # CPU; the values are the same bit for bit either way).
    return jax.lax.optimization_barrier(mirrored)


def _identity_attitude(maps: Array) -> Array:
    """(M, X+2, Y+2, 4) observation channels 0-3 -> (M, X+2, Y+2, 5) with the rotation channel of the identity.

    The rotation channel holds the attitude's 3 x 3 matrix around the agent
    (`mapping_jax.observation`); for the planar action sets it is the identity:
    1 at the agent's cell and its two diagonal neighbours (+1, +1), (-1, -1).
    """
    agent = (maps[..., 3] > -1.0).astype(maps.dtype)
    identity = agent + jnp.roll(agent, (1, 1), axis=(1, 2)) + jnp.roll(agent, (-1, -1), axis=(1, 2))
    return jnp.concatenate([maps, identity[..., None]], axis=-1)


def mirror_transitions(key: Array, obs: Array, action: Array, next_obs: Array, action_set: str):
    """Each of M transitions (obs (M, X+2, Y+2, 5), action (M,), next_obs) mirrored by its own uniformly drawn
    mirror of `MIRRORS`: an augmentation of sampled replay (`agents.config.ReplayConfig.mirror`), whose
    rewards, discounts and returns a mirror leaves as they are. Returns (obs, action, next_obs)."""
    g = jax.random.randint(key, action.shape, 0, len(MIRRORS))
    action = jnp.asarray(mirrored_actions(action_set))[g, action]
    return mirror_observation(obs, g), action, mirror_observation(next_obs, g)


def mirrored_actions(action_set: str) -> np.ndarray:
    """(4, A) int32: row g, column a = the index of the move that mirror g (`MIRRORS`) makes of move a.

    ValueError for an action set that is not planar (its turns change the attitude).
    """
    if action_set not in PLANAR:
        raise ValueError(f"the map's mirrors need a planar action set (planar4, planar8), got {action_set!r}")
    moves = [tuple(m) for m in action_table_numpy(action_set)[0].tolist()]
    signs = [(-1 if fx else 1, -1 if fy else 1) for fx, fy in MIRRORS]
    return np.array([[moves.index((sx * dx, sy * dy, dz)) for dx, dy, dz in moves] for sx, sy in signs], np.int32)


class MirroredQ:
    """apply_fn(variables, obs (M, X+2, Y+2, 5)) -> (M, A) Q-values averaged over the 4 mirrors of the map.

    Wraps any apply_fn of the same signature (`agents.runs.GreedyQ`). Equal
    wrappers hash equally, so `agents.policies.q_policy` jits once per network.
    """

    def __init__(self, apply_fn: Callable[[Any, Array], Array], action_set: str) -> None:
        self.apply_fn, self.action_set = apply_fn, action_set
        self.actions = mirrored_actions(action_set)

    def __call__(self, variables: Any, obs: Array) -> Array:
        g = jnp.repeat(jnp.arange(len(MIRRORS)), obs.shape[0])
        mirrored = mirror_observation(jnp.concatenate([obs] * len(MIRRORS)), g)  # (4M, ...), mirror g in block g
        q = self.apply_fn(variables, mirrored).reshape((len(MIRRORS),) + obs.shape[:1] + (-1,))  # (4, M, A)
        return jnp.mean(jnp.stack([q[g][:, self.actions[g]] for g in range(len(MIRRORS))]), axis=0)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MirroredQ) and (other.apply_fn, other.action_set) == (self.apply_fn, self.action_set)

    def __hash__(self) -> int:
        return hash((MirroredQ, self.apply_fn, self.action_set))
