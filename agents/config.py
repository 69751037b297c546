"""Typed training configurations for DDDQN and Rainbow, the paper's presets, CLI overrides.

    config = get_config("cpu", total_env_steps=2_000_000)          # preset + overrides
    config = apply_overrides(config, ["lr=3e-4", "torso=deep"])    # `--set key=value` strings
    config.env_params()                                            # the training env (EnvParams)

`TrainConfig` is a frozen, hashable dataclass: it is closed over by the
jitted training functions, so two configs that compare equal compile to the
same program. `__post_init__` validates every field and raises one
`ValueError` listing all problems.

Presets (`PRESETS`): the paper's runs (section 5.1 `dddqn_small`, section 5.2
/ Table 1 `rainbow_large*`) with the paper's hyper-parameters, and `cpu`, a
setting tuned to learn within about an hour on a 2-core CPU (large env,
collision-free, many parallel envs, larger learning rate, smaller buffer).
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any, Literal

from mapping_jax.types import EnvParams

Algorithm = Literal["rainbow", "dddqn"]
Torso = Literal["deep", "shallow"]
PriorityMode = Literal["q_normalised", "td", "loss", "uniform"]
PerScheme = Literal["proportional", "rank"]
ExplorationMode = Literal["entropy", "linear", "none"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on. Units: env steps unless noted.

    "env steps" count transitions summed over the `num_envs` parallel envs.
    """

    name: str = "custom"
    seed: int = 0

    # ---- environment (training) ------------------------------------------
    env_preset: Literal["small", "large"] = "large"
    reward_l: float = 1.0  # l of eq. 26
    reward_h: float = 25.0  # h of eq. 27; math.inf = no entropy reward
    max_steps: int = 0  # episode length; 0 = the preset's (400 large, 800 small)
    collision_free: bool = True  # forbid illegal actions, store them as terminal r=-1 (Figure 9)
    train_start: Literal["random", "centre"] = "random"
    generated_maps: int = 0  # maps of the learned generator added to the real training maps (mapping_jax.maps.mixed_split)

    # ---- network -----------------------------------------------------------
    algorithm: Algorithm = "rainbow"  # rainbow: C51 + noisy; dddqn: expected Q, epsilon-greedy
    torso: Torso = "deep"
    dueling: bool = True
    num_atoms: int = 51
    v_min: float = -10.0
    v_max: float = 60.0
    sigma0: float = 0.5  # noisy-layer initial sigma

    # ---- optimisation ------------------------------------------------------
    lr: float = 1e-6
    adam_eps: float = 1.5e-4
    max_grad_norm: float = 10.0  # 0 = no clipping
    huber_delta: float = 0.0  # DDDQN only; 0 = squared TD error (eq. 23)
    gamma: float = 0.99
    n_step: int = 3
    batch_size: int = 32
    target_update_period: int = 2000  # gradient updates between target-net copies

    # ---- replay (modified PER, eq. 21-22 and 31) -----------------------------
    buffer_size: int = 1_500_000  # transitions (time rows x num_envs); illegal ones share their state's row
    priority: PriorityMode = "q_normalised"  # eq. 31 | plain |TD| | C51 cross-entropy | uniform
    priority_alpha: float = 0.5
    priority_beta0: float = 0.4  # IS exponent, annealed linearly to 1 over total_env_steps
    priority_eps: float = 1e-3
    per_scheme: PerScheme = "proportional"  # P ~ (signal + eps)^alpha | P ~ rank^-alpha (the paper, eq. 21)
    rank_every: int = 1000  # rank scheme: gradient updates between re-rankings (a full sort)
    q_floor: float = 0.1  # |Q| floor in the eq. 31 denominator (reward units)
    belief_dtype: Literal["int8", "float16"] = "int8"  # stored log-odds (clipped to +-belief_clip)
    belief_clip: float = 20.0

    # ---- schedule ----------------------------------------------------------
    num_envs: int = 32
    total_env_steps: int = 10_000_000
    learning_starts: int = 20_000  # transitions in the buffer before the first update
    env_steps_per_update: int = 8  # replay ratio: one gradient update per this many env steps
    iterations_per_chunk: int = 250  # env-batch steps per jitted chunk (one lax.scan)

    # ---- exploration (eq. 30) ------------------------------------------------
    exploration: ExplorationMode = "entropy"  # eps = theta / H(s), theta decays exponentially
    theta0: float = 0.0  # 0 = X * Y * log 2, so eps = 1 on a fresh map
    theta_final: float = 0.01  # theta reaches theta0 * theta_final at theta_decay_steps
    theta_decay_steps: int = 5_000_000
    eps_start: float = 1.0  # "linear" mode only
    eps_final: float = 0.01
    exploration_off_step: int = 5_000_000  # eps = 0 (and noisy acting off) from here; 0 = never
    noisy_acting_off_with_exploration: bool = True

    # ---- host loop -----------------------------------------------------------
    eval_every_env_steps: int = 250_000  # 0 = no periodic evaluation
    eval_episodes: int = 40  # one episode per validation map (repeats if fewer maps)
    checkpoint_every_chunks: int = 10
    keep_checkpoints: int = 2

    def __post_init__(self) -> None:
        problems = []

        def need(ok: bool, message: str) -> None:
            if not ok:
                problems.append(message)

        need(self.env_preset in ("small", "large"), f"env_preset must be 'small' or 'large', got {self.env_preset!r}")
        need(self.reward_l > 0, f"reward_l must be > 0, got {self.reward_l}")
        need(self.reward_h > 0, f"reward_h must be > 0 (inf = no entropy reward), got {self.reward_h}")
        need(self.max_steps >= 0, f"max_steps must be >= 0 (0 = preset), got {self.max_steps}")
        need(self.generated_maps >= 0, f"generated_maps must be >= 0, got {self.generated_maps}")
        need(self.train_start in ("random", "centre"), f"train_start must be random or centre, got {self.train_start!r}")
        need(self.algorithm in ("rainbow", "dddqn"), f"algorithm must be 'rainbow' or 'dddqn', got {self.algorithm!r}")
        need(self.torso in ("deep", "shallow"), f"torso must be 'deep' or 'shallow', got {self.torso!r}")
        need(self.num_atoms >= 2, f"num_atoms must be >= 2, got {self.num_atoms}")
        need(self.v_max > self.v_min, f"v_max must exceed v_min, got [{self.v_min}, {self.v_max}]")
        need(self.sigma0 >= 0, f"sigma0 must be >= 0, got {self.sigma0}")
        need(math.isfinite(self.lr) and self.lr > 0, f"lr must be a positive finite number, got {self.lr}")
        need(self.adam_eps > 0, f"adam_eps must be > 0, got {self.adam_eps}")
        need(self.max_grad_norm >= 0, f"max_grad_norm must be >= 0, got {self.max_grad_norm}")
        need(self.huber_delta >= 0, f"huber_delta must be >= 0, got {self.huber_delta}")
        need(0.0 <= self.gamma < 1.0, f"gamma must be in [0, 1), got {self.gamma}")
        need(self.n_step >= 1, f"n_step must be >= 1, got {self.n_step}")
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        need(self.target_update_period >= 1, f"target_update_period must be >= 1, got {self.target_update_period}")
        need(self.num_envs >= 1, f"num_envs must be >= 1, got {self.num_envs}")
        need(self.buffer_size >= self.num_envs * (self.n_step + 2),
             f"buffer_size={self.buffer_size} must hold at least num_envs * (n_step + 2) = "
             f"{self.num_envs * (self.n_step + 2)} transitions")
        need(self.batch_size <= self.buffer_size, f"batch_size={self.batch_size} exceeds buffer_size={self.buffer_size}")
        need(self.priority in ("q_normalised", "td", "loss", "uniform"),
             f"priority must be q_normalised, td, loss or uniform, got {self.priority!r}")
        need(not (self.priority == "loss" and self.algorithm == "dddqn"), "priority='loss' needs algorithm='rainbow'")
        need(self.priority_alpha >= 0, f"priority_alpha must be >= 0, got {self.priority_alpha}")
        need(0 <= self.priority_beta0 <= 1, f"priority_beta0 must be in [0, 1], got {self.priority_beta0}")
        need(self.priority_eps > 0, f"priority_eps must be > 0, got {self.priority_eps}")
        need(self.per_scheme in ("proportional", "rank"),
             f"per_scheme must be proportional or rank, got {self.per_scheme!r}")
        need(not (self.per_scheme == "rank" and self.priority == "uniform"),
             "per_scheme='rank' needs a non-uniform priority")
        need(self.rank_every >= 1, f"rank_every must be >= 1, got {self.rank_every}")
        need(self.q_floor > 0, f"q_floor must be > 0, got {self.q_floor}")
        need(self.belief_dtype in ("int8", "float16"), f"belief_dtype must be int8 or float16, got {self.belief_dtype!r}")
        need(self.belief_clip > 0, f"belief_clip must be > 0, got {self.belief_clip}")
        need(self.total_env_steps >= 1, f"total_env_steps must be >= 1, got {self.total_env_steps}")
        need(self.learning_starts >= self.batch_size,
             f"learning_starts={self.learning_starts} must be >= batch_size={self.batch_size}")
        need(self.learning_starts <= self.buffer_size,
             f"learning_starts={self.learning_starts} exceeds buffer_size={self.buffer_size}")
        need(self.env_steps_per_update >= 1, f"env_steps_per_update must be >= 1, got {self.env_steps_per_update}")
        if self.env_steps_per_update >= 1 and self.num_envs >= 1:
            a, b = self.num_envs, self.env_steps_per_update
            need(a % b == 0 or b % a == 0,
                 f"num_envs={a} and env_steps_per_update={b} must divide one another")
        need(self.iterations_per_chunk >= 1, f"iterations_per_chunk must be >= 1, got {self.iterations_per_chunk}")
        if self.env_steps_per_update >= 1 and self.num_envs >= 1 and self.iterations_per_chunk >= 1:
            k = max(1, self.env_steps_per_update // self.num_envs)
            need(self.iterations_per_chunk % k == 0,
                 f"iterations_per_chunk={self.iterations_per_chunk} must be a multiple of "
                 f"env_steps_per_update // num_envs = {k}")
        need(self.exploration in ("entropy", "linear", "none"),
             f"exploration must be entropy, linear or none, got {self.exploration!r}")
        need(self.theta0 >= 0, f"theta0 must be >= 0 (0 = X*Y*log 2), got {self.theta0}")
        need(0 < self.theta_final <= 1, f"theta_final must be in (0, 1], got {self.theta_final}")
        need(self.theta_decay_steps >= 1, f"theta_decay_steps must be >= 1, got {self.theta_decay_steps}")
        need(0 <= self.eps_final <= self.eps_start <= 1, "need 0 <= eps_final <= eps_start <= 1")
        need(self.exploration_off_step >= 0, f"exploration_off_step must be >= 0 (0 = never), got {self.exploration_off_step}")
        need(self.eval_every_env_steps >= 0, "eval_every_env_steps must be >= 0")
        need(self.eval_episodes >= 1, f"eval_episodes must be >= 1, got {self.eval_episodes}")
        need(self.checkpoint_every_chunks >= 0, "checkpoint_every_chunks must be >= 0 (0 = only at the end)")
        need(self.keep_checkpoints >= 1, "keep_checkpoints must be >= 1")
        if not problems:
            try:
                self.env_params()
            except ValueError as error:
                problems.append(str(error))
        if problems:
            raise ValueError(f"invalid TrainConfig {self.name!r}: " + "; ".join(problems))

    # ---- derived -----------------------------------------------------------
    @property
    def distributional(self) -> bool:
        return self.algorithm == "rainbow"

    @property
    def noisy(self) -> bool:
        return self.algorithm == "rainbow"

    @property
    def buffer_rows(self) -> int:
        """Time rows of the replay ring; each row holds one step of every env."""
        return self.buffer_size // self.num_envs

    @property
    def updates_per_iteration(self) -> int:
        return max(1, self.num_envs // self.env_steps_per_update)

    @property
    def iterations_per_update(self) -> int:
        return max(1, self.env_steps_per_update // self.num_envs)

    @property
    def env_steps_per_chunk(self) -> int:
        return self.num_envs * self.iterations_per_chunk

    @property
    def num_chunks(self) -> int:
        """Chunks needed to reach total_env_steps (the last one may overshoot)."""
        return -(-self.total_env_steps // self.env_steps_per_chunk)

    def env_params(self) -> EnvParams:
        """The training env: the preset with this config's rewards, horizon and collision mode."""
        overrides: dict[str, Any] = dict(
            reward_l=self.reward_l,
            reward_h=self.reward_h,
            collision_mode="forbid" if self.collision_free else "terminate",
            start=self.train_start,
        )
        if self.max_steps:
            overrides["max_steps"] = self.max_steps
        return EnvParams.preset(self.env_preset, **overrides)

    def eval_env_params(self) -> EnvParams:
        """Validation protocol (section 5): start at the map centre, collisions forbidden."""
        return dataclasses.replace(self.env_params(), collision_mode="forbid", start="centre")

    def theta_start(self) -> float:
        x, y, _ = self.env_params().grid_shape
        return self.theta0 if self.theta0 > 0 else x * y * math.log(2.0)

    # ---- (de)serialisation ---------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s): {', '.join(unknown)}")
        return cls(**data)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.from_dict(json.loads(text))


# ---------------------------------------------------------------------------
# Presets
# ---------------------------------------------------------------------------

# Shared by the paper's runs: 10M steps, theta decaying over 5M, a 1.5M rank-based PER buffer.
_PAPER_COMMON = dict(
    collision_free=False,
    total_env_steps=10_000_000,
    theta_decay_steps=5_000_000,
    buffer_size=1_500_000,
    num_envs=8,
    batch_size=32,
    env_steps_per_update=4,
    learning_starts=50_000,
    target_update_period=8000,
    per_scheme="rank",
)

_PAPER_RAINBOW = dict(
    _PAPER_COMMON,
    algorithm="rainbow",
    env_preset="large",
    torso="deep",
    reward_l=1.0,
    reward_h=25.0,
    lr=1e-6,
    exploration_off_step=5_000_000,
)

PRESETS: dict[str, dict[str, Any]] = {
    # Section 5.1: DDDQN on the small map, l = 10, h = 100, Adam 1e-7, 800 steps.
    "dddqn_small": dict(
        _PAPER_COMMON,
        algorithm="dddqn",
        env_preset="small",
        torso="shallow",
        reward_l=10.0,
        reward_h=100.0,
        lr=1e-7,
        n_step=1,
        priority="q_normalised",
        exploration_off_step=0,  # 0 = never switched off
    ),
    # Section 5.2 / Table 1 (large map, l = 1). The base run is h = 25 with collisions terminal.
    "rainbow_large": dict(_PAPER_RAINBOW),
    "rainbow_large_no_entropy": {**_PAPER_RAINBOW, "reward_h": math.inf},
    "rainbow_large_h10": {**_PAPER_RAINBOW, "reward_h": 10.0},
    "rainbow_large_h100": {**_PAPER_RAINBOW, "reward_h": 100.0},
    "rainbow_large_shallow": {**_PAPER_RAINBOW, "reward_h": 100.0, "torso": "shallow"},
    "rainbow_large_collision_free": {**_PAPER_RAINBOW, "reward_h": 25.0, "collision_free": True},
    # Learns fast on a 2-core CPU: large env, collision-free, shallow torso, many envs, big lr.
    "cpu": dict(
        algorithm="rainbow",
        env_preset="large",
        torso="shallow",
        reward_l=1.0,
        reward_h=25.0,
        collision_free=True,
        lr=2.5e-4,
        adam_eps=1.5e-4,
        n_step=3,
        gamma=0.97,
        v_min=-5.0,
        v_max=35.0,
        batch_size=64,
        num_envs=32,
        env_steps_per_update=16,
        buffer_size=160_000,
        learning_starts=10_000,
        target_update_period=1000,
        total_env_steps=960_000,  # about 40 minutes at ~400 env steps/s on 2 cores
        theta_decay_steps=480_000,
        theta_final=0.02,
        exploration_off_step=768_000,
        iterations_per_chunk=250,
        eval_every_env_steps=100_000,
        checkpoint_every_chunks=10,
    ),
    # A few seconds of training: tests and smoke runs.
    "tiny": dict(
        algorithm="rainbow",
        env_preset="large",
        torso="shallow",
        collision_free=True,
        lr=1e-3,
        batch_size=16,
        num_envs=4,
        n_step=3,
        buffer_size=2_000,
        learning_starts=64,
        env_steps_per_update=4,
        target_update_period=50,
        total_env_steps=4_000,
        theta_decay_steps=2_000,
        exploration_off_step=3_000,
        iterations_per_chunk=50,
        eval_every_env_steps=0,
        eval_episodes=2,
        checkpoint_every_chunks=1,
    ),
}


def get_config(name: str, **overrides: Any) -> TrainConfig:
    """The preset `name` with field overrides. Unknown names / fields raise ValueError."""
    if name not in PRESETS:
        raise ValueError(f"unknown config {name!r}; choose one of: {', '.join(sorted(PRESETS))}")
    fields = {**PRESETS[name], "name": name}
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(TrainConfig)})
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s): {', '.join(unknown)}")
    return TrainConfig(**{**fields, **overrides})


# ---------------------------------------------------------------------------
# `--set key=value` parsing
# ---------------------------------------------------------------------------


def _parse_value(field: dataclasses.Field, text: str) -> Any:
    """Parse `text` as the type of `field` (bool, int, float, str, Literal)."""
    hints = typing.get_type_hints(TrainConfig)
    kind = hints[field.name]
    origin = typing.get_origin(kind)
    if origin is Literal:
        choices = typing.get_args(kind)
        if text not in choices:
            raise ValueError(f"{field.name} must be one of {', '.join(map(str, choices))}, got {text!r}")
        return text
    if kind is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{field.name} expects a boolean (true/false), got {text!r}")
    if kind is int:
        try:
            value = float(text.replace("_", ""))
        except ValueError:
            raise ValueError(f"{field.name} expects an integer, got {text!r}") from None
        if not value.is_integer():
            raise ValueError(f"{field.name} expects an integer, got {text!r}")
        return int(value)
    if kind is float:
        try:
            return float(text.replace("_", ""))  # accepts inf, 1e-4
        except ValueError:
            raise ValueError(f"{field.name} expects a number, got {text!r}") from None
    return text


def apply_overrides(config: TrainConfig, assignments: list[str] | tuple[str, ...]) -> TrainConfig:
    """Apply `key=value` strings (the CLI's `--set`) to `config`; validates the result."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    updates: dict[str, Any] = {}
    for assignment in assignments:
        if "=" not in assignment:
            raise ValueError(f"--set expects key=value, got {assignment!r}")
        key, text = assignment.split("=", 1)
        key = key.strip()
        if key not in fields:
            raise ValueError(f"unknown config field {key!r}; known: {', '.join(sorted(fields))}")
        updates[key] = _parse_value(fields[key], text.strip())
    return dataclasses.replace(config, **updates)
