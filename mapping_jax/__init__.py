"""mapping_jax: a JAX-native simulator for underwater litter mapping with a sonar-like sensor.

Functional, gymnax-style API (all pure; jit with `params` static, vmap over envs):

    params = EnvParams.large()
    maps = default_bank(params)                  # the shipped real seafloor maps
    obs, state = reset(key, params, maps)
    obs, state, reward, terminated, truncated, info = step(key, state, action, params)
"""

from mapping_jax.env import (
    draw_noise,
    init_state,
    legal_action_mask,
    reset,
    step,
    step_auto_reset,
    step_with_noise,
)
from mapping_jax.observation import observe
from mapping_jax.types import EnvParams, EnvState, StepNoise

__all__ = [
    "EnvParams",
    "EnvState",
    "StepNoise",
    "draw_noise",
    "init_state",
    "legal_action_mask",
    "observe",
    "reset",
    "step",
    "step_auto_reset",
    "step_with_noise",
]
