"""The paper's training runs and two practical ones, composed from config parts.

    config = get_config("rainbow_large")                    # section 5.2, Table 1
    config = get_config("cpu", schedule=dict(total_env_steps=2_000_000))

Presets (`PRESETS`): section 5.1 `dddqn_small`, section 5.2 / Table 1
`rainbow_large*` with the paper's hyper-parameters; `cpu`, tuned to learn
within about an hour on a 2-core CPU (large env, collision-free, shallow
torso, many parallel envs, larger learning rate, smaller buffer); `cpu_ego`,
`cpu` with the egocentric view and staggered episode starts; `cpu_value`,
`cpu_ego` plus a channel of the reward each cell still pays under the
litter's depth prior; `cpu_value_2h`, `cpu_value` on a schedule that fills
two hours of the 2-core machine for one run alone; `cpu_move`,
`cpu_move_2h`, the same two with each move's sensing rate beside the
torso's features (`agents.views.move_values`); `cpu_pose`, `cpu_move`
with that value map at every pose within two moves (`agents.views.pose_values`);
`cpu_stack`, `cpu_pose` with gamma 0.95 and 150 generated training maps;
`cpu_gamma90`, `cpu_stack` with gamma 0.9; `cpu_no_entropy`, `cpu_gamma90` rewarded
for litter only (no entropy term); `cpu_move_head`, `cpu_no_entropy` with a move head shared by all
moves and its parameters' moving average as the policy; `cpu_short_episodes`, `cpu_move_head` trained on
200-step episodes, the learning study's best after 50 steps; `cpu_deep`, `cpu_move_head` with the deep
torso; `cpu_deep_short`, `cpu_deep` on 200-step episodes; `cpu_mirror`, `cpu_deep_short` with
the map's mirrors in replay and acting, the study's best; `tiny`
(seconds: tests and smoke runs) and `coverage` (the 2D coverage gridworld of
section 4, Figures 7-8).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from agents.config import (PARTS, EnvConfig, ExplorationConfig, NetworkConfig, OptimiserConfig, ReplayConfig,
                           ScheduleConfig, TrainConfig)

# Shared by the paper's runs: 10M steps, theta decaying over 5M, a 1.5M rank-based PER buffer.
_PAPER_REPLAY = ReplayConfig(buffer_size=1_500_000, batch_size=32, scheme="rank")
_PAPER_SCHEDULE = ScheduleConfig(num_envs=8, total_env_steps=10_000_000, learning_starts=50_000,
                                 env_steps_per_update=4)
_PAPER_RAINBOW = TrainConfig(
    env=EnvConfig(preset="large", litter_divisor=1.0, entropy_divisor=25.0, collision_free=False),
    network=NetworkConfig(algorithm="rainbow", torso="deep"),
    optimiser=OptimiserConfig(lr=1e-6, target_update_period=8000),
    replay=_PAPER_REPLAY,
    exploration=ExplorationConfig(decay_steps=5_000_000, off_step=5_000_000),
    schedule=_PAPER_SCHEDULE,
)


def _with(config: TrainConfig, **parts: dict[str, Any]) -> TrainConfig:
    """`config` with some fields of some parts replaced: _with(c, env=dict(entropy_divisor=10.0))."""
    return dataclasses.replace(config, **{p: dataclasses.replace(getattr(config, p), **f) for p, f in parts.items()})


# Learns fast on a 2-core CPU: large env, collision-free, shallow torso, many envs, big lr.
_CPU = TrainConfig(
    env=EnvConfig(preset="large", litter_divisor=1.0, entropy_divisor=25.0, collision_free=True),
    network=NetworkConfig(algorithm="rainbow", torso="shallow", v_min=-5.0, v_max=35.0),
    optimiser=OptimiserConfig(lr=2.5e-4, adam_eps=1.5e-4, target_update_period=1000),
    replay=ReplayConfig(buffer_size=160_000, batch_size=64, n_step=3, gamma=0.97),
    exploration=ExplorationConfig(decay_steps=480_000, theta_final=0.02, off_step=768_000),
    schedule=ScheduleConfig(num_envs=32, env_steps_per_update=16, learning_starts=10_000,
                            total_env_steps=960_000,  # about 40 minutes at ~400 env steps/s on 2 cores
                            iterations_per_chunk=250, eval_every_env_steps=100_000, checkpoint_every_chunks=10),
)

_CPU_VALUE = _with(_CPU, network=dict(view="egocentric_value"), exploration=dict(decay_steps=360_000, off_step=576_000),
                   schedule=dict(stagger_starts=True, total_env_steps=720_000))
_CPU_POSE = _with(_CPU_VALUE, network=dict(move_values=True, pose_radius=2))
_CPU_VALUE_2H = _with(_CPU_VALUE, exploration=dict(decay_steps=960_000, off_step=1_536_000),
                      schedule=dict(total_env_steps=1_920_000))
_CPU_STACK = _with(_CPU_POSE, env=dict(generated_maps=150), replay=dict(gamma=0.95))
_CPU_GAMMA90 = _with(_CPU_STACK, replay=dict(gamma=0.9))
_CPU_NO_ENTROPY = _with(_CPU_GAMMA90, env=dict(entropy_divisor=math.inf))
_CPU_MOVE_HEAD = _with(_CPU_NO_ENTROPY, network=dict(move_head=True), optimiser=dict(policy_ema=0.9998))

PRESETS: dict[str, TrainConfig] = {
    # Section 5.1: DDDQN on the small map, l = 10, h = 100, Adam 1e-7, 800 steps, exploration never off.
    "dddqn_small": _with(
        _PAPER_RAINBOW,
        env=dict(preset="small", litter_divisor=10.0, entropy_divisor=100.0),
        network=dict(algorithm="dddqn", torso="shallow"),
        optimiser=dict(lr=1e-7),
        replay=dict(n_step=1, priority="q_normalised"),
        exploration=dict(off_step=None),
    ),
    # Section 5.2 / Table 1 (large map, l = 1). The base run is h = 25 with collisions terminal.
    "rainbow_large": _PAPER_RAINBOW,
    "rainbow_large_no_entropy": _with(_PAPER_RAINBOW, env=dict(entropy_divisor=math.inf)),
    "rainbow_large_h10": _with(_PAPER_RAINBOW, env=dict(entropy_divisor=10.0)),
    "rainbow_large_h100": _with(_PAPER_RAINBOW, env=dict(entropy_divisor=100.0)),
    "rainbow_large_shallow": _with(_PAPER_RAINBOW, env=dict(entropy_divisor=100.0), network=dict(torso="shallow")),
    "rainbow_large_collision_free": _with(_PAPER_RAINBOW, env=dict(collision_free=True)),
    "cpu": _CPU,
    # The learning study's best setting so far (experiments/study.py): the network sees an
    # agent-centred two-scale view (views.egocentric_view) and the envs' episodes are staggered.
    "cpu_ego": _with(_CPU, network=dict(view="egocentric"), schedule=dict(stagger_starts=True)),
    # cpu_ego plus the value channel: the reward each cell still pays under the litter's depth prior
    # (views.value_channel), read from the observation; the study's best (results/study.md),
    # on the schedule its three seeds were trained with (720k env steps, about 90 minutes with three at once).
    "cpu_value": _CPU_VALUE,
    # cpu_value on a schedule that fills two hours of this 2-core machine for one run alone: 1.92M env steps,
    # 119k updates (about 105 minutes at ~300 env steps/s, plus validation), exploration scaled with it.
    "cpu_value_2h": _CPU_VALUE_2H,
    # cpu_value plus each move's sensing rate (views.move_values, the planner's value map at the pose the move
    # leads to) at the torso's dense layer; its own 720k and two-hour schedules are cpu_value's and cpu_value_2h's.
    "cpu_move": _with(_CPU_VALUE, network=dict(move_values=True)),
    "cpu_move_2h": _with(_CPU_VALUE_2H, network=dict(move_values=True)),
    # cpu_move plus the same value map at every pose within two moves (views.pose_values, 25 values; the 8 move
    # values are among them, kept so that the study's move_pose2 runs are this preset's runs bit for bit).
    "cpu_pose": _CPU_POSE,
    # cpu_pose plus the two other single changes that were ahead of their control after 50 steps: a shorter
    # horizon (gamma 0.95, the study's value_gamma95) and 150 maps of the learned generator beside the 67 real
    # training maps (value_gan150); the study's pose_stack, the best 3-seed mean of round 6 (results/study.md).
    "cpu_stack": _CPU_STACK,
    # cpu_stack with the planner's own discount, gamma 0.9 (an effective horizon of about 10 moves): the study's
    # stack_gamma90, the best 3-seed mean of round 7 (results/study.md).
    "cpu_gamma90": _CPU_GAMMA90,
    # cpu_gamma90 rewarded for the litter it finds only (entropy_divisor=inf: the paper's h -> infinity,
    # Figure 15's ablation): the study's g90_no_entropy, the best 3-seed mean of round 9 (results/study.md).
    "cpu_no_entropy": _CPU_NO_ENTROPY,
    # cpu_no_entropy plus a per-move advantage term whose weights all moves share (networks.MoveHead), validated
    # and saved as the moving average of its parameters (optimiser.policy_ema, mean age 5000 updates): the study's
    # ne_move_head_ema, the best 3-seed mean from step 300 on (results/study.md, round 14).
    "cpu_move_head": _CPU_MOVE_HEAD,
    # cpu_move_head trained on episodes of 200 steps (validation still plays 400): twice the share of episode
    # beginnings in the replay. The study's mh_ep200 (round 16): more litter over the first ~200 steps, a little
    # less from step 300 on; the first 3-seed mean with >= 30 items after 50 steps.
    "cpu_short_episodes": _with(_CPU_MOVE_HEAD, env=dict(max_steps=200)),
    # cpu_move_head with the deep residual torso of Figure 18 on the same 720k env steps (1.7x the compute per env
    # step): the study's mh_deep (rounds 17-18), behind or level with some planner at the fewest of the steps 25-400.
    "cpu_deep": _with(_CPU_MOVE_HEAD, network=dict(torso="deep")),
    # cpu_deep trained on 200-step episodes (as cpu_short_episodes): the study's mh_deep_ep200 (rounds 17-20), the
    # best 3-seed mean at every reported step and behind some planner at the fewest steps 25-400 (135 of 376).
    "cpu_deep_short": _with(_CPU_MOVE_HEAD, network=dict(torso="deep"), env=dict(max_steps=200)),
    # cpu_deep_short with the map's mirrors (agents.symmetry): each sampled transition mirrored at random, and the
    # greedy policy acting on Q averaged over the four mirrors (which training never reads). The study's
    # mh_deep_mirror acting mirrored (round 23): behind some planner at the fewest steps 25-400.
    "cpu_mirror": _with(_CPU_MOVE_HEAD, network=dict(torso="deep", mirror_acting=True), env=dict(max_steps=200),
                        replay=dict(mirror=True)),
    # A few seconds of training: tests and smoke runs.
    "tiny": TrainConfig(
        env=EnvConfig(preset="large", collision_free=True),
        network=NetworkConfig(algorithm="rainbow", torso="shallow"),
        optimiser=OptimiserConfig(lr=1e-3, target_update_period=50),
        replay=ReplayConfig(buffer_size=2_000, batch_size=16, n_step=3),
        exploration=ExplorationConfig(decay_steps=2_000, off_step=3_000),
        schedule=ScheduleConfig(num_envs=4, learning_starts=64, env_steps_per_update=4, total_env_steps=4_000,
                                iterations_per_chunk=50, eval_every_env_steps=None, eval_episodes=2,
                                checkpoint_every_chunks=1),
    ),
    # Section 4, Figures 7-8: coverage of a 2D obstacle grid, collision-free, shallow torso on the agent-centred
    # view (views.grid_egocentric_view; on the global 12 x 12 image the learner did not learn these layouts).
    "coverage": TrainConfig(
        env=EnvConfig(kind="coverage", layout="random", collision_free=True, max_steps=100),
        network=NetworkConfig(algorithm="rainbow", torso="shallow", view="egocentric_grid", v_min=-2.0, v_max=20.0),
        optimiser=OptimiserConfig(lr=1e-3, target_update_period=200),
        replay=ReplayConfig(buffer_size=50_000, batch_size=64, n_step=3, gamma=0.95),
        exploration=ExplorationConfig(decay_steps=100_000, theta_final=0.02, off_step=150_000),
        schedule=ScheduleConfig(num_envs=16, env_steps_per_update=8, learning_starts=2_000, total_env_steps=200_000,
                                iterations_per_chunk=250, eval_every_env_steps=None, eval_episodes=8),
    ),
}


def get_config(name: str, **parts: dict[str, Any]) -> TrainConfig:
    """The preset `name`, named `name`, with some fields of some parts replaced (`_with`).

    Unknown presets, parts or fields raise ValueError.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown config {name!r}; choose one of: {', '.join(sorted(PRESETS))}")
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f"unknown TrainConfig part(s): {', '.join(unknown)}; parts are {', '.join(PARTS)}")
    config = PRESETS[name]
    try:
        config = _with(config, **parts)
    except TypeError as error:  # an unknown field name of a part
        raise ValueError(f"unknown TrainConfig field: {error}") from None
    return dataclasses.replace(config, name=name)
