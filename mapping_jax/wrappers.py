"""Gymnasium interface to the functional env: one env, and a vmapped batch.

Importing this module registers the id "mapping_jax/UnderwaterMapping-v0"
(import it before `gymnasium.make`):

    import gymnasium
    import mapping_jax.wrappers  # registers the id
    env = gymnasium.make("mapping_jax/UnderwaterMapping-v0", preset="large")
    envs = gymnasium.make_vec("mapping_jax/UnderwaterMapping-v0", num_envs=16, preset="small")

Keyword options (both classes): `preset` ("small" or "large"), or `params`
(an `EnvParams`, which wins over preset), any `EnvParams` field as an override
(e.g. `start="centre"`, `max_steps=100`), and `maps` (a `MapBank`; default:
all shipped real maps, `mapping_jax.maps.default_bank(params)`).

Spaces: observation Box([-1, 1], float32, params.obs_shape), i.e. (X + 2, Y + 2, 5)
channels last (see `mapping_jax.observation`); action Discrete(params.n_actions).
Episodes truncate at `params.max_steps` inside the env (no TimeLimit wrapper).
`step` raises a ValueError for an action outside the space (a float, 99, -1);
the maps are validated against the params when the env is made.

Keys (so that a rollout equals the functional API step for step). The env
keeps one JAX key chain: `reset(seed=s)` restarts it at `jax.random.PRNGKey(s)`;
every reset and every step takes `key, sub = jax.random.split(key)` and passes
`sub` to `mapping_jax.env.reset` / `step`. `reset()` without a seed continues
the chain (the very first one starts it from `self.np_random`). Equivalent code:

    key = jax.random.PRNGKey(s)
    key, sub = jax.random.split(key); obs, state = reset(sub, params, maps)
    key, sub = jax.random.split(key); obs, state, r, term, trunc, info = step(sub, state, a, params)

The vector env runs environment i as the single env seeded with seed + i (the
gymnasium convention), every env with its own key chain, vmapped and jitted.
`autoreset_mode` (keyword option of the vector env) is one of:

* NEXT_STEP (the default, what gymnasium's vector wrappers such as
  `RecordEpisodeStatistics` and `NormalizeObservation` expect): the step that
  ends an episode returns its last observation; the next `step` call resets
  that env (its action is ignored) and returns the new episode's first
  observation with reward 0 and terminated = truncated = False. The reset
  uses the next key of that env's chain, exactly as a single env's `reset()`
  after the episode would. The env's step infos are masked out ("_key" False)
  for the envs reset in that call.
* SAME_STEP: when an episode ends, the returned observation is already the
  first one of the next episode (reset with the next key of that env's
  chain); the last observation of the finished episode is in info["final_obs"]
  (a batched array, valid where info["_final_obs"] is True). The other info
  entries are the env's step infos (for finished envs: those of the
  episode's last step), each with its "_key" mask.

Both modes cost the same (every call computes the step and a reset and keeps
one). `gymnasium.make_vec(..., vectorization_mode="async")` runs single envs
in subprocesses; JAX is multithreaded, so start them with
`vector_kwargs={"context": "spawn"}` (the default fork can deadlock).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from mapping_jax import env as functional
from mapping_jax.maps.bank import validate_source
from mapping_jax.types import EnvParams

ENV_ID = "mapping_jax/UnderwaterMapping-v0"
INFO_KEYS = (
    "litter_found", "false_positives", "entropy", "discovered", "labelled", "collision",
    "action_requested", "action_taken", "reward_litter", "reward_entropy",
)


def make_params(preset: str = "large", params: EnvParams | None = None, **overrides) -> EnvParams:
    """The EnvParams of the keyword options: `params` if given, else the preset with overrides."""
    if params is not None:
        return dataclasses.replace(params, **overrides)
    return EnvParams.preset(preset, **overrides)


def _default_maps(params: EnvParams):
    from mapping_jax.maps import default_bank

    return default_bank(params)


def _spaces(params: EnvParams) -> tuple[spaces.Box, spaces.Discrete]:
    observation = spaces.Box(low=-1.0, high=1.0, shape=params.obs_shape, dtype=np.float32)
    return observation, spaces.Discrete(params.n_actions)


def _check_actions(actions: Any, space: spaces.Discrete, shape: tuple[int, ...]) -> np.ndarray:
    """`actions` as an int array of `shape`, or a ValueError if any is outside the Discrete space."""
    array = np.asarray(actions)
    if array.dtype.kind not in "iu" or array.size != math.prod(shape):
        raise ValueError(
            f"actions must be {'an integer' if not shape else f'{shape[0]} integers'} in 0..{space.n - 1} "
            f"(the action space is Discrete({space.n})), got {actions!r}"
        )
    array = array.reshape(shape)
    bad = (array < 0) | (array >= space.n)
    if bad.any():
        raise ValueError(f"action {array[bad].flat[0]} is outside the action space Discrete({space.n}) (0..{space.n - 1})")
    return array


def _render_belief(state, params: EnvParams, scale: int = 8) -> np.ndarray:
    """(X * scale, Y * scale, 3) uint8: belief from yellow (b = 0) to blue (b = 1), agent in red."""
    b = np.asarray(jax.nn.sigmoid(state.belief), np.float64)[..., None]
    yellow, blue = np.array([245, 211, 0]), np.array([31, 79, 180])
    image = ((1 - b) * yellow + b * blue).astype(np.uint8)
    x, y = int(state.position[0]), int(state.position[1])
    image[x, y] = (220, 20, 60)
    return np.kron(image, np.ones((scale, scale, 1), np.uint8))


# Jitted once for all instances: envs of the same params (static) and map shapes share one program.
_reset = jax.jit(functional.reset, static_argnums=1)
_step = jax.jit(functional.step, static_argnums=3)


def _reset_one(key: jax.Array, params: EnvParams, maps: Any):
    key, sub = jax.random.split(key)
    obs, state = functional.reset(sub, params, maps)
    return key, obs, state


@functools.partial(jax.jit, static_argnums=1)
def _vector_reset(keys: jax.Array, params: EnvParams, maps: Any):
    return jax.vmap(_reset_one, in_axes=(0, None, None))(keys, params, maps)


@functools.partial(jax.jit, static_argnums=(5, 6))
def _vector_step(keys, states, actions, needs_reset, maps, params: EnvParams, same_step: bool):
    """Each env's step and auto-reset; needs_reset: (N,) bool, the env's episode ended at the previous
    call (NEXT_STEP only)."""

    def step_one(key, state, action, needs_reset):
        key, sub = jax.random.split(key)
        obs, stepped, reward, terminated, truncated, info = functional.step(sub, state, action, params)
        if same_step:
            done = terminated | truncated
            key_after_reset, reset_obs, reset_state = _reset_one(key, params, maps)
            key = jnp.where(done, key_after_reset, key)
        else:  # the key `sub` resets instead of stepping, as a single env's reset() would use it
            done = needs_reset
            reset_obs, reset_state = functional.reset(sub, params, maps)
            reward = jnp.where(done, 0.0, reward)
            terminated, truncated = terminated & ~done, truncated & ~done
        next_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, stepped)
        next_obs = jnp.where(done, reset_obs, obs)
        return key, next_obs, next_state, reward, terminated, truncated, info, obs

    return jax.vmap(step_one)(keys, states, actions, needs_reset)


class UnderwaterMappingEnv(gymnasium.Env):
    """One underwater-mapping env (see the module docstring for options and keys).

    `self.state` is the current `EnvState`; `self.params` the configuration.
    Info of `step`: the scalars of `mapping_jax.env.step` as Python numbers.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        preset: str = "large",
        params: EnvParams | None = None,
        maps: Any = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self.params = make_params(preset, params, **overrides)
        self.maps = validate_source(_default_maps(self.params) if maps is None else maps, self.params)
        self.observation_space, self.action_space = _spaces(self.params)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._key: jax.Array | None = None
        self.state = None

    def _next_key(self) -> jax.Array:
        self._key, sub = jax.random.split(self._key)
        return sub

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        elif self._key is None:
            self._key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        obs, self.state = _reset(self._next_key(), self.params, self.maps)
        return np.asarray(obs), {"map_id": int(self.state.map_id), "augmentation": int(self.state.augmentation)}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        action = _check_actions(action, self.action_space, ())
        obs, self.state, reward, terminated, truncated, info = _step(
            self._next_key(), self.state, jnp.asarray(action, jnp.int32), self.params
        )
        info = {k: np.asarray(info[k]).item() for k in INFO_KEYS}
        return np.asarray(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        return _render_belief(self.state, self.params)


class UnderwaterMappingVectorEnv(VectorEnv):
    """`num_envs` envs in one vmapped, jitted step; auto-reset NEXT_STEP or SAME_STEP (module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        preset: str = "large",
        params: EnvParams | None = None,
        maps: Any = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **overrides: Any,
    ) -> None:
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {autoreset_mode!r}")
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.params = make_params(preset, params, **overrides)
        self.maps = validate_source(_default_maps(self.params) if maps is None else maps, self.params)
        self.num_envs = int(num_envs)
        self.single_observation_space, self.single_action_space = _spaces(self.params)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._keys: jax.Array | None = None
        self._needs_reset = np.zeros(self.num_envs, bool)
        self.state = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"need {self.num_envs} seeds, got {len(seed)}")
            seeds = [int(s) for s in seed]
            super().reset(seed=seeds[0])
        elif seed is not None:
            seeds = [int(seed) + i for i in range(self.num_envs)]
            super().reset(seed=int(seed))
        else:
            super().reset(seed=None)
            seeds = None if self._keys is not None else list(self.np_random.integers(0, 2**31 - 1, self.num_envs))
        if seeds is not None:
            self._keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
        self._keys, obs, self.state = _vector_reset(self._keys, self.params, self.maps)
        self._needs_reset = np.zeros(self.num_envs, bool)
        info = {"map_id": np.asarray(self.state.map_id), "_map_id": np.ones(self.num_envs, bool)}
        return np.asarray(obs), info

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        actions = jnp.asarray(_check_actions(actions, self.single_action_space, (self.num_envs,)), jnp.int32)
        same_step = self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        self._keys, obs, self.state, reward, terminated, truncated, step_info, final_obs = _vector_step(
            self._keys, self.state, actions, jnp.asarray(self._needs_reset), self.maps, self.params, same_step
        )
        terminated, truncated = np.asarray(terminated), np.asarray(truncated)
        info: dict[str, Any] = {}
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
            for k in INFO_KEYS:
                info[k], info[f"_{k}"] = np.asarray(step_info[k]), np.ones(self.num_envs, bool)
            info["final_obs"], info["_final_obs"] = np.asarray(final_obs), terminated | truncated
        else:
            stepped = ~self._needs_reset
            for k in INFO_KEYS:
                info[k], info[f"_{k}"] = np.asarray(step_info[k]), stepped
            self._needs_reset = terminated | truncated
        return np.asarray(obs), np.asarray(reward, np.float64), terminated, truncated, info


def register() -> None:
    """Register ENV_ID with gymnasium (done at import; calling again is harmless)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="mapping_jax.wrappers:UnderwaterMappingEnv",
            vector_entry_point="mapping_jax.wrappers:UnderwaterMappingVectorEnv",
            kwargs={"preset": "large"},
        )


register()
