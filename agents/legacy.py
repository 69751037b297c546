"""Configs saved before the config had parts: one flat dataclass, where 0 meant "off".

`agents.config.TrainConfig.from_dict` reads such a config.json through
`from_legacy`, and `agents.overrides` accepts the old flat names in `--set`.
"""

from __future__ import annotations

from typing import Any, Iterable


# old flat name -> (part, new name)
LEGACY_FIELDS: dict[str, tuple[str, str]] = {
    "env_preset": ("env", "preset"), "reward_l": ("env", "litter_divisor"), "reward_h": ("env", "entropy_divisor"),
    "max_steps": ("env", "max_steps"), "collision_free": ("env", "collision_free"),
    "train_start": ("env", "train_start"), "belief_dtype": ("env", "belief_dtype"),
    "belief_clip": ("env", "belief_clip"), "generated_maps": ("env", "generated_maps"),
    "algorithm": ("network", "algorithm"), "torso": ("network", "torso"), "dueling": ("network", "dueling"),
    "view": ("network", "view"), "stagger_starts": ("schedule", "stagger_starts"),
    "num_atoms": ("network", "num_atoms"), "v_min": ("network", "v_min"), "v_max": ("network", "v_max"),
    "sigma0": ("network", "sigma0"),
    "lr": ("optimiser", "lr"), "adam_eps": ("optimiser", "adam_eps"), "max_grad_norm": ("optimiser", "max_grad_norm"),
    "huber_delta": ("optimiser", "huber_delta"), "target_update_period": ("optimiser", "target_update_period"),
    "gamma": ("replay", "gamma"), "n_step": ("replay", "n_step"), "batch_size": ("replay", "batch_size"),
    "buffer_size": ("replay", "buffer_size"), "priority": ("replay", "priority"),
    "priority_alpha": ("replay", "alpha"), "priority_beta0": ("replay", "beta0"), "priority_eps": ("replay", "eps"),
    "per_scheme": ("replay", "scheme"), "rank_every": ("replay", "rank_every"), "q_floor": ("replay", "q_floor"),
    "num_envs": ("schedule", "num_envs"), "total_env_steps": ("schedule", "total_env_steps"),
    "learning_starts": ("schedule", "learning_starts"), "env_steps_per_update": ("schedule", "env_steps_per_update"),
    "iterations_per_chunk": ("schedule", "iterations_per_chunk"),
    "eval_every_env_steps": ("schedule", "eval_every_env_steps"), "eval_episodes": ("schedule", "eval_episodes"),
    "checkpoint_every_chunks": ("schedule", "checkpoint_every_chunks"), "keep_checkpoints": ("schedule", "keep_checkpoints"),
    "exploration": ("exploration", "mode"), "theta0": ("exploration", "theta0"),
    "theta_final": ("exploration", "theta_final"), "theta_decay_steps": ("exploration", "decay_steps"),
    "eps_start": ("exploration", "eps_start"), "eps_final": ("exploration", "eps_final"),
    "exploration_off_step": ("exploration", "off_step"),
    "noisy_acting_off_with_exploration": ("exploration", "noisy_acting_off"),
}
# Fields of grouped configs renamed since: (part, old name) -> new name.
RENAMED: dict[tuple[str, str], str] = {("env", "reward_l"): "litter_divisor", ("env", "reward_h"): "entropy_divisor"}
# Old fields where 0 meant "off" / "the preset's": None now.
LEGACY_ZERO_IS_NONE = {"max_steps", "max_grad_norm", "huber_delta", "theta0", "exploration_off_step",
                        "eval_every_env_steps", "checkpoint_every_chunks"}


def from_legacy(flat: dict[str, Any], parts: Iterable[str]) -> dict[str, Any]:
    """The grouped dict (one dict per part of `parts`) of an old flat config dict (unknown names are kept, for the
    error message)."""
    grouped: dict[str, Any] = {part: {} for part in parts}
    for name, value in flat.items():
        if name in ("name", "seed"):
            grouped[name] = value
        elif name in LEGACY_FIELDS:
            part, new = LEGACY_FIELDS[name]
            grouped[part][new] = None if (name in LEGACY_ZERO_IS_NONE and value == 0) else value
        else:
            grouped[name] = value
    return grouped
