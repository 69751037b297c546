"""The underwater-mapping env as a gymnax `Environment`, for gymnax-based learners.

    from mapping_jax.gymnax_env import UnderwaterMapping
    env = UnderwaterMapping(EnvParams.large())          # static config on the instance
    env_params = env.default_params                      # pytree: training maps, max_steps_in_episode
    obs, state = env.reset(key, env_params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, env_params)

gymnax (an optional dependency, in the `dev` extra) jits `reset`/`step` with
the env instance static and `env_params` traced, so the static `EnvParams`
lives on the instance and `env_params` (a `GymnaxParams` pytree) holds what
may change between calls: the map source and `max_steps_in_episode`.
Evaluating on other maps is a params swap:

    train_maps, val_maps = shipped_split(env.params)
    val_params = env.default_params.replace(maps=val_maps)

Step APIs. gymnax 1.x returns six values (obs, state, reward, terminated,
truncated, info); gymnax 0.0.x, and libraries written for it such as rejax
0.1.3, expect five (obs, state, reward, done, info) with done = terminated or
truncated. `step_api="six"` or `"five"` picks one; the default `"auto"`
follows the installed gymnax. Either way `step` auto-resets exactly as
`mapping_jax.env.step_auto_reset` does (the same key split, the same reset
state), and `info` holds, besides the env's step info (litter_found,
false_positives, entropy, ...):

* `terminated`, `truncated` () bool and `discount` () float32 (0 at a
  termination, 1 otherwise, also at a time-out), so a five-value learner can
  still bootstrap at time-outs;
* `legal_action_mask` (A,) bool of the returned state (the next action's
  mask; for the first action of an episode use `env.legal_action_mask(state)`);
* `final_observation`: the last observation of an episode that just ended.

Time-outs come from `max_steps_in_episode` (a traced leaf; the static
`EnvParams.max_steps` only sets its default).
"""

from __future__ import annotations

import functools
import importlib.metadata
from typing import Any, Literal

import chex
import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from mapping_jax import env as functional
from mapping_jax.maps.bank import validate_source
from mapping_jax.observation import observe
from mapping_jax.types import EnvParams, EnvState

StepAPI = Literal["auto", "five", "six"]


@struct.dataclass
class GymnaxParams:
    """The traced half of the configuration (a pytree; gymnax's `env_params`).

    maps: a map source with `sample(key)` (a `MapBank` or `TerrainGenerator`).
    max_steps_in_episode: () int32, the time-out horizon.
    """

    maps: Any
    max_steps_in_episode: chex.Array


def installed_step_api() -> Literal["five", "six"]:
    """The step API of the installed gymnax: "six" from version 1.0 on, else "five"."""
    major = int(importlib.metadata.version("gymnax").split(".")[0])
    return "six" if major >= 1 else "five"


class UnderwaterMapping(environment.Environment):
    """gymnax `Environment` over `mapping_jax.env` (see the module docstring).

    Args:
      params: the static `EnvParams` (default: the large preset).
      maps: the map source of `default_params` (default: the training split
        of the shipped maps, `shipped_split(params)[0]`; the 40 held-out maps
        are never in it).
      step_api: "five", "six" or "auto" (the installed gymnax's).
    """

    def __init__(self, params: EnvParams | None = None, maps: Any = None, step_api: StepAPI = "auto") -> None:
        super().__init__()
        self.params = EnvParams.large() if params is None else params
        if not isinstance(self.params, EnvParams):
            raise TypeError(f"params must be an EnvParams, got {type(self.params).__name__}")
        if step_api not in ("auto", "five", "six"):
            raise ValueError(f"step_api must be 'auto', 'five' or 'six', got {step_api!r}")
        self.step_api = installed_step_api() if step_api == "auto" else step_api
        if maps is None:
            from mapping_jax.maps import shipped_split

            maps = shipped_split(self.params)[0]
        else:
            validate_source(maps, self.params)
        self._maps = maps
        self._last_checked = None

    @property
    def default_params(self) -> GymnaxParams:
        return GymnaxParams(maps=self._maps, max_steps_in_episode=jnp.int32(self.params.max_steps))

    @property
    def name(self) -> str:
        return "UnderwaterMapping"

    @property
    def num_actions(self) -> int:
        return self.params.n_actions

    def action_space(self, params: GymnaxParams | None = None) -> spaces.Discrete:
        return spaces.Discrete(self.params.n_actions)

    def observation_space(self, params: GymnaxParams | None = None) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, self.params.obs_shape, jnp.float32)

    # ---- gymnax hooks ------------------------------------------------------
    def reset_env(self, key: chex.PRNGKey, params: GymnaxParams) -> tuple[chex.Array, EnvState]:
        return functional.reset(key, self.params, params.maps)

    def step_env(self, key, state: EnvState, action, params: GymnaxParams):
        """One step without auto-reset: (obs, state, reward, terminated, info)."""
        obs, state, reward, terminated, _, info = functional.step(key, state, action, self.params)
        return obs, state, reward, terminated, info

    def get_obs(self, state: EnvState, params: GymnaxParams | None = None, key=None) -> chex.Array:
        return observe(state, self.params)

    def is_truncated(self, state: EnvState, params: GymnaxParams) -> chex.Array:
        return state.step >= params.max_steps_in_episode

    def legal_action_mask(self, state: EnvState) -> chex.Array:
        """(A,) bool: the actions that are legal in `state`."""
        return functional.legal_action_mask(state, self.params)

    # ---- the public API (the same under every gymnax version) ---------------
    def _checked(self, params: GymnaxParams | None) -> GymnaxParams:
        """`params` (default: `default_params`) after checking swapped-in maps against the env's EnvParams.

        Maps handed over by `params.replace(maps=...)` are validated once (the
        last ones checked are remembered); inside a jit trace, where they are
        tracers, nothing can be checked (`validate_source`).
        """
        if params is None:
            return self.default_params
        if params.maps is not self._maps and params.maps is not self._last_checked:
            validate_source(params.maps, self.params)
            self._last_checked = params.maps
        return params

    def reset(self, key: chex.PRNGKey, params: GymnaxParams | None = None) -> tuple[chex.Array, EnvState]:
        """(obs (X+2, Y+2, 5) float32, state) of a fresh episode."""
        return self._reset(key, self._checked(params))

    def step(self, key: chex.PRNGKey, state: EnvState, action, params: GymnaxParams | None = None):
        """One step with auto-reset; five or six values by `step_api` (module docstring)."""
        return self._step(key, state, action, self._checked(params))

    @functools.partial(jax.jit, static_argnames=("self",))
    def _reset(self, key: chex.PRNGKey, params: GymnaxParams) -> tuple[chex.Array, EnvState]:
        return self.reset_env(key, params)

    @functools.partial(jax.jit, static_argnames=("self",))
    def _step(self, key: chex.PRNGKey, state: EnvState, action, params: GymnaxParams):
        key_step, key_reset = jax.random.split(key)  # as in mapping_jax.env.step_auto_reset
        obs, next_state, reward, terminated, info = self.step_env(key_step, state, action, params)
        truncated = self.is_truncated(next_state, params) & ~terminated
        done = terminated | truncated
        _, reset_state = self.reset_env(key_reset, params)
        next_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, next_state)
        info = {
            **info,
            "terminated": terminated,
            "truncated": truncated,
            "discount": 1.0 - terminated.astype(jnp.float32),
            "legal_action_mask": self.legal_action_mask(next_state),
            "final_observation": obs,
        }
        obs = observe(next_state, self.params)
        if self.step_api == "five":
            return obs, next_state, reward, done, info
        return obs, next_state, reward, terminated, truncated, info
