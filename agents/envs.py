"""The env interface the learner depends on, and its two implementations.

    env = make_env(config.env, train_maps)       # mapping env on a MapBank, or the coverage gridworld
    obs, state = env.reset(key)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action)   # auto-resets

A `LearnerEnv` is a bundle of pure, unbatched functions (the learner vmaps
them) plus the static facts the learner needs. `step` resets an episode that
ended (its obs/state are the next episode's) and its `info` holds at least
`collision` (the requested action was illegal), `action_requested` and
`action_taken` (collision-free training stores both, Figure 9) and the
`episode_metrics`. The replay stores `compact(state)` (small dtypes) and
rebuilds the observation with `expand`; a learned policy acts from the
observation and `legal_mask` only, never from ground truth.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from agents.config import EnvConfig

Array = jax.Array


class LearnerEnv(NamedTuple):
    """What the learner needs from an environment (all functions pure, one env, no batch axis)."""

    obs_shape: tuple[int, ...]
    num_actions: int
    collision_penalty: float  # reward of a stored illegal transition (Figure 9)
    initial_entropy: float  # H of a fresh episode: eq. 30's theta0 default (eps = 1 at the start)
    max_steps: int  # horizon: an episode is truncated when its state's `step` count reaches max_steps
    episode_metrics: tuple[str, ...]  # info values reported at the end of each episode
    reset: Callable[[Array], tuple[Array, Any]]  # key -> (obs, state)
    step: Callable[[Array, Any, Array], tuple]  # (key, state, action) -> (obs, state, reward, terminated, truncated, info)
    observe: Callable[[Any], Array]  # state -> obs (obs_shape) float32
    legal_mask: Callable[[Any], Array]  # state -> (num_actions,) bool
    entropy: Callable[[Any], Array]  # state -> () float32 H(s), the uncertainty left (eq. 30)
    compact: Callable[[Any], Any]  # state -> storable pytree (small dtypes)
    expand: Callable[[Any], Array]  # compact(state) -> obs, bitwise what `observe` would give up to storage rounding
    expert: Callable[[int], Any] | None = None  # horizon -> `agents.demos.Expert` (None: no expert, no demos)
    # (key, obs (M, ...), action (M,), next_obs) -> the same, each transition mapped by a random symmetry of the env
    # (None: none known); `agents.config.ReplayConfig.mirror` applies it to every sampled batch
    mirror: Callable[[Array, Array, Array, Array], tuple[Array, Array, Array]] | None = None
    # q_fn (obs (M, ...) -> (M, A) Q-values) -> the same averaged over the env's symmetries (None: none known);
    # `agents.config.ExplorationConfig.mirrored` acts on it in the training envs
    mirror_q: Callable[[Callable[[Array], Array]], Callable[[Array], Array]] | None = None


def make_env(config: EnvConfig, maps: Any = None) -> LearnerEnv:
    """The training env of an `EnvConfig`: `mapping_env` on `maps` (a MapBank) or `coverage_env`."""
    if config.kind == "mapping":
        if maps is None:
            raise ValueError("the mapping env needs training maps (a MapBank)")
        env = mapping_env(config, maps)
    else:
        env = coverage_env(config, maps)
    if config.short_steps is not None:
        env = with_short_episodes(env, config.short_steps, config.short_fraction)
    return env


def with_short_episodes(env: LearnerEnv, steps: int, fraction: float) -> LearnerEnv:
    """`env` whose episodes are truncated after `steps` steps with probability `fraction` (drawn at each reset),
    else after `env.max_steps`.

    A short episode starts its `step` count at `max_steps - steps`, so the env's own time-out cuts it; no
    observation reads the count. Truncation is not terminal, so the learner bootstraps across it as at max_steps.
    """
    if not 1 <= steps < env.max_steps:
        raise ValueError(f"short episodes must be 1..{env.max_steps - 1} steps long, got {steps}")
    offset = env.max_steps - steps

    def shorten(key, state, fresh):
        short = fresh & jax.random.bernoulli(key, fraction)
        return state.replace(step=jnp.where(short, state.step + offset, state.step).astype(state.step.dtype))

    def reset(key):
        key, key_length = jax.random.split(key)
        obs, state = env.reset(key)
        return obs, shorten(key_length, state, True)

    def step(key, state, action):
        obs, state, reward, terminated, truncated, info = env.step(key, state, action)
        return obs, shorten(jax.random.fold_in(key, 1), state, terminated | truncated), reward, terminated, truncated, info

    return env._replace(reset=reset, step=step)


# ---------------------------------------------------------------------------
# The underwater mapping env
# ---------------------------------------------------------------------------


@struct.dataclass
class MappingRecord:
    """A mapping-env state as the replay stores it (about 1 KB on 32 x 32)."""

    belief: Array  # (X, Y) int8 quantised log-odds (or float16)
    map_id: Array  # () int16
    augmentation: Array  # () int8
    position: Array  # (3,) int16
    rotation: Array  # (3, 3) int8


@struct.dataclass
class _ObsState:
    """The four EnvState fields `observe` reads (duck-typed stand-in)."""

    heights: Array
    belief: Array
    position: Array
    rotation: Array


def mapping_env(config: EnvConfig, maps: Any) -> LearnerEnv:
    """`mapping_jax.env` on `maps` (`sample(key)` for resets, `get(map_id, aug)` to rebuild stored states).

    Concrete maps are checked against the env here (`validate_source`): a
    ValueError names heights out of the range or a wrong grid.
    """
    from agents.demos import Expert
    from agents.planner import planner_policy
    from agents.symmetry import PLANAR, MirroredQ, mirror_transitions
    from mapping_jax.env import legal_action_mask, reset, step_auto_reset
    from mapping_jax.maps.bank import validate_source
    from mapping_jax.observation import observe

    params = config.params()
    validate_source(maps, params)
    scale = 127.0 / config.belief_clip
    int8 = config.belief_dtype == "int8"

    def compact(state) -> MappingRecord:
        clipped = jnp.clip(state.belief, -config.belief_clip, config.belief_clip)
        belief = jnp.round(clipped * scale).astype(jnp.int8) if int8 else clipped.astype(jnp.float16)
        return MappingRecord(belief=belief, map_id=state.map_id.astype(jnp.int16),
                             augmentation=state.augmentation.astype(jnp.int8),
                             position=state.position.astype(jnp.int16), rotation=state.rotation.astype(jnp.int8))

    def expand(record: MappingRecord) -> Array:
        heights = maps.get(record.map_id.astype(jnp.int32), record.augmentation.astype(jnp.int32)).heights
        belief = record.belief.astype(jnp.float32) / scale if int8 else record.belief.astype(jnp.float32)
        state = _ObsState(heights=heights, belief=belief, position=record.position.astype(jnp.int32),
                          rotation=record.rotation.astype(jnp.int32))
        return observe(state, params)

    def expert(horizon: int) -> Expert:
        """The planner of `agents.planner` (the learner's reward, given horizon, discount 0.9)."""
        planner = planner_policy(horizon)
        return Expert(init=lambda state: planner.init(None, state, params),
                      act=lambda key, state, carry: planner.act(key, None, state, carry, params)[0])

    size_x, size_y, _ = params.grid_shape
    planar = params.action_set in PLANAR  # the map's mirrors are symmetries of the env (agents.symmetry)
    return LearnerEnv(
        obs_shape=params.obs_shape,
        num_actions=params.n_actions,
        collision_penalty=params.collision_penalty,
        initial_entropy=size_x * size_y * math.log(2.0),
        max_steps=params.max_steps,
        episode_metrics=("litter_found", "false_positives", "discovered"),
        reset=lambda key: reset(key, params, maps),
        step=lambda key, state, action: step_auto_reset(key, state, action, params, maps),
        observe=lambda state: observe(state, params),
        legal_mask=lambda state: legal_action_mask(state, params),
        entropy=lambda state: state.entropy_sum,
        compact=compact,
        expand=expand,
        expert=expert,
        mirror=(lambda key, obs, action, next_obs: mirror_transitions(key, obs, action, next_obs, params.action_set))
        if planar else None,
        mirror_q=(lambda q_fn: lambda obs: MirroredQ(lambda _, o: q_fn(o), params.action_set)(None, obs))
        if planar else None,
    )


# ---------------------------------------------------------------------------
# The coverage gridworld (section 4)
# ---------------------------------------------------------------------------


@struct.dataclass
class CoverageRecord:
    """A gridworld state as the replay stores it."""

    visits: Array  # (H, W) int8
    position: Array  # (2,) int8
    layout_id: Array  # () int16


def coverage_env(config: EnvConfig, layouts: Any = None) -> LearnerEnv:
    """`mapping_jax.gridworld` on `layouts` ((N, H, W) bool), by default `config.layout`.

    `config.layout` "random": 64 random 12 x 12 layouts (key 0); rows of '#' and '.' joined by '/': that
    layout; else one named layout.
    """
    from mapping_jax import gridworld as gw

    if layouts is None:
        if config.layout == "random":
            layouts = gw.random_layouts(jax.random.key(0), 64)
        elif "/" in config.layout:
            layouts = gw.parse_layout(config.layout.replace("/", "\n"))[None]
        else:
            layouts = gw.layout_bank((config.layout,))
    bank = jnp.asarray(layouts, bool)
    params = gw.GridParams(max_steps=config.horizon(),
                           collision_mode="forbid" if config.collision_free else "terminate")

    def compact(state) -> CoverageRecord:
        return CoverageRecord(visits=state.visits.astype(jnp.int8), position=state.position.astype(jnp.int8),
                              layout_id=state.layout_id.astype(jnp.int16))

    def expand(record: CoverageRecord) -> Array:
        layout_id = record.layout_id.astype(jnp.int32)
        state = gw.GridState(obstacles=bank[layout_id], visits=record.visits.astype(jnp.int32),
                             position=record.position.astype(jnp.int32), step=jnp.zeros((), jnp.int32),
                             layout_id=layout_id)
        return gw.observe(state, params)

    height, width = bank.shape[1:]
    return LearnerEnv(
        obs_shape=(height, width, 3),
        num_actions=params.n_actions,
        collision_penalty=params.collision_penalty,
        initial_entropy=float(height * width),
        max_steps=params.max_steps,
        episode_metrics=("coverage",),
        reset=lambda key: gw.reset(key, params, bank),
        step=lambda key, state, action: gw.step_auto_reset(key, state, action, params, bank),
        observe=lambda state: gw.observe(state, params),
        legal_mask=lambda state: gw.legal_action_mask(state, params),
        entropy=lambda state: jnp.sum(gw.entropy(state, params)),
        compact=compact,
        expand=expand,
    )


# ---------------------------------------------------------------------------
# Rolling out a policy that sees only the observation and the legal mask
# ---------------------------------------------------------------------------


def rollout_returns(env: LearnerEnv, act: Callable[[Array, Array, Array], Array], key: Array,
                    episodes: int, steps: int) -> Array:
    """(episodes,) undiscounted return of `act(key, obs, legal) -> action` over `steps` steps, jitted.

    The policy sees the observation and the legal-action mask only.
    """

    def episode(key):
        key_reset, key_run = jax.random.split(key)
        obs, state = env.reset(key_reset)

        def body(carry, key):
            obs, state, total = carry
            key_act, key_step = jax.random.split(key)
            action = act(key_act, obs, env.legal_mask(state))
            obs, state, reward, *_ = env.step(key_step, state, action)
            return (obs, state, total + reward), None

        (_, _, total), _ = jax.lax.scan(body, (obs, state, jnp.float32(0.0)), jax.random.split(key_run, steps))
        return total

    return jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))
