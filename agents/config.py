"""Typed training configurations, one part per component.

    config = get_config("cpu")                                         # a preset (agents.presets)
    config = apply_overrides(config, ["optimiser.lr=3e-4", "torso=deep"])   # `--set` (agents.overrides)
    config.env.params()                                                # the training env (EnvParams)

A `TrainConfig` is a frozen, hashable tree of parts, each read by one component:

  env          `EnvConfig`          which env, its rewards, horizon, collision mode, replay storage of its state
  network      `NetworkConfig`      agents.networks
  optimiser    `OptimiserConfig`    the loss and Adam (agents.learner)
  replay       `ReplayConfig`       agents.replay: capacity, batch, n-step targets, PER
  exploration  `ExplorationConfig`  agents.exploration (eq. 30)
  schedule     `ScheduleConfig`     the learner's and the run's timing

Every part checks its own fields (types included: an int field rejects 10.5,
a bool rejects "yes", floats must be finite unless marked) and `TrainConfig`
the rules that span parts; construction raises one `ValueError` listing every
problem. `None` means "off" / "the default of the env" wherever a field can
be switched off. `TrainConfig.from_dict` also reads the flat config.json of
runs saved before the parts existed (`agents.legacy`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import types
import typing
from typing import Any, Literal, Optional

from agents.legacy import RENAMED, from_legacy
from mapping_jax.gridworld import LAYOUTS
from mapping_jax.types import EnvParams

INF_OK = {"allow_inf": True}  # field metadata: math.inf is a meaningful value (e.g. entropy_divisor)


# ---------------------------------------------------------------------------
# Field type checks
# ---------------------------------------------------------------------------


def _type_problem(name: str, value: Any, kind: Any, allow_inf: bool) -> str | None:
    """Why `value` is not a `kind` (None if it is). Handles Optional, Literal, bool, int, float, str, tuples."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _type_problem(name, value, inner[0], allow_inf) if len(inner) == 1 else None
    if origin is Literal:
        return None if value in args else f"{name} must be one of {', '.join(map(repr, args))}, got {value!r}"
    if kind is bool:
        return None if isinstance(value, bool) else f"{name} must be a bool, got {value!r}"
    if kind is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        return None if ok else f"{name} must be an integer, got {value!r}"
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return f"{name} must be a number, got {value!r}"
        if math.isnan(value) or (math.isinf(value) and not allow_inf):
            return f"{name} must be finite, got {value!r}"
        return None
    if kind is str:
        return None if isinstance(value, str) else f"{name} must be a string, got {value!r}"
    if origin is tuple:
        return None if isinstance(value, tuple) else f"{name} must be a tuple, got {value!r}"
    return None


def check_fields(obj: Any) -> list[str]:
    """Type problems of every field of the dataclass `obj`; ints given to float fields become floats."""
    hints = typing.get_type_hints(type(obj))
    problems = []
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        problem = _type_problem(field.name, value, hints[field.name], field.metadata.get("allow_inf", False))
        if problem:
            problems.append(problem)
        elif hints[field.name] in (float, Optional[float]) and isinstance(value, numbers.Real):
            object.__setattr__(obj, field.name, float(value))
    return problems


class _Part:
    """Mixin of the config parts: type checks, then `rules()`; one ValueError listing all problems."""

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError(f"invalid {type(self).__name__}: " + "; ".join(problems))

    def problems(self) -> list[str]:
        problems = check_fields(self)
        return problems or [message for ok, message in self.rules() if not ok]

    def rules(self) -> list[tuple[bool, str]]:
        return []


# ---------------------------------------------------------------------------
# The parts
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EnvConfig(_Part):
    """The training env. `kind` "mapping": the litter-mapping env on the preset `preset`;
    "coverage": the 2D coverage gridworld (`mapping_jax.gridworld`) on the layout `layout`."""

    kind: Literal["mapping", "coverage"] = "mapping"
    preset: Literal["small", "large"] = "large"
    litter_divisor: float = 1.0  # l of eq. 26 (a divisor: R_L = new litter cells / l)
    entropy_divisor: float = dataclasses.field(default=25.0, metadata=INF_OK)  # h of eq. 27; inf = no entropy reward
    # training episode length; None = the preset's (400 large, 800 small; 100 coverage). Validation and evaluation
    # always run the preset's length (`eval_params`).
    max_steps: Optional[int] = None
    # mixed training lengths: with probability short_fraction (drawn at each reset) an episode is truncated after
    # short_steps steps instead (`agents.envs.with_short_episodes`); None = every episode max_steps long
    short_steps: Optional[int] = None
    short_fraction: float = 0.5
    collision_free: bool = True  # forbid illegal actions, store them as terminal r = -1 (Figure 9)
    train_start: Literal["random", "centre"] = "random"
    generated_maps: int = 0  # mapping: maps of the learned generator added to the real training maps (maps.mixed_split)
    belief_dtype: Literal["int8", "float16"] = "int8"  # mapping: stored log-odds, clipped to +-belief_clip
    belief_clip: float = 20.0
    # coverage: a layout of `mapping_jax.gridworld.LAYOUTS`, "random", or rows of '#' (obstacle) and '.' (free)
    # joined by '/' ("..../.#../....")
    layout: str = "random"

    def rules(self):
        return [
            (self.litter_divisor > 0, f"litter_divisor must be > 0, got {self.litter_divisor}"),
            (self.entropy_divisor > 0, f"entropy_divisor must be > 0 (inf = no entropy reward), got {self.entropy_divisor}"),
            (self.max_steps is None or self.max_steps >= 1, f"max_steps must be >= 1 (None = preset), got {self.max_steps}"),
            (self.short_steps is None or self.short_steps >= 1, f"short_steps must be >= 1 (None = off), got {self.short_steps}"),
            (self.short_steps is None or self.short_steps < self.horizon(),
             f"short_steps must be < the training episode length {self.horizon()}, got {self.short_steps}"),
            (0 < self.short_fraction <= 1, f"short_fraction must be in (0, 1], got {self.short_fraction}"),
            (self.belief_clip > 0, f"belief_clip must be > 0, got {self.belief_clip}"),
            (self.generated_maps >= 0, f"generated_maps must be >= 0, got {self.generated_maps}"),
            (self.layout == "random" or "/" in self.layout or self.layout in LAYOUTS,
             f"layout must be 'random', one of {', '.join(LAYOUTS)} or rows joined by '/', got {self.layout!r}"),
        ]

    def horizon(self) -> int:
        """The training episode length: max_steps, or the preset's (100 on the coverage gridworld)."""
        if self.max_steps is not None:
            return self.max_steps
        return 100 if self.kind == "coverage" else EnvParams.preset(self.preset).max_steps

    def params(self) -> EnvParams:
        """The mapping env's EnvParams: the preset with these rewards, horizon and collision mode."""
        overrides: dict[str, Any] = dict(
            litter_divisor=self.litter_divisor,
            entropy_divisor=self.entropy_divisor,
            collision_mode="forbid" if self.collision_free else "terminate",
            start=self.train_start,
        )
        if self.max_steps is not None:
            overrides["max_steps"] = self.max_steps
        return EnvParams.preset(self.preset, **overrides)

    def network_env_params(self) -> EnvParams | None:
        """What `agents.networks.make_network` is given: the mapping env's params (None for the gridworld)."""
        return self.params() if self.kind == "mapping" else None

    def eval_params(self) -> EnvParams:
        """Validation protocol (section 5): start at the map centre, collisions forbidden, the preset's episode
        length whatever the training episodes' (`max_steps`)."""
        return dataclasses.replace(self.params(), collision_mode="forbid", start="centre",
                                   max_steps=EnvParams.preset(self.preset).max_steps)


# The env each agent-centred view reads (the global view reads any).
VIEW_ENV = {"egocentric": "mapping", "egocentric_value": "mapping", "egocentric_grid": "coverage"}


@dataclasses.dataclass(frozen=True)
class NetworkConfig(_Part):
    """agents.networks.QNetwork. "rainbow": C51 head + noisy layers; "dddqn": expected Q, epsilon-greedy."""

    algorithm: Literal["rainbow", "dddqn"] = "rainbow"
    torso: Literal["deep", "shallow"] = "deep"
    # the observation as it is | agent-centred (views.egocentric_view) | agent-centred plus the
    # reward each cell still pays under the litter's depth prior (views.value_channel) | the coverage
    # gridworld's agent-centred view (views.grid_egocentric_view)
    view: Literal["global", "egocentric", "egocentric_value", "egocentric_grid"] = "global"
    local_radius: Optional[int] = None  # None = off; r: the (2r+1)^2 cells around the agent, raw, into the dense layer
    move_values: bool = False  # each move's sensing rate (the planner's value map at its pose) into the dense layer
    pose_radius: Optional[int] = None  # None = off; r: the value map at the (2r+1)^2 poses within r moves, too
    move_head: bool = False  # a per-move advantage term, its weights shared by all moves (networks.MoveHead)
    dueling: bool = True
    num_atoms: int = 51
    v_min: float = -10.0
    v_max: float = 60.0
    sigma0: float = 0.5  # noisy-layer initial sigma
    mirror_acting: bool = False  # the greedy policy (validation, evaluation) averages Q over the env's mirrors

    @property
    def rainbow(self) -> bool:
        """Distributional (C51) head and noisy layers: the two go together here."""
        return self.algorithm == "rainbow"

    def rules(self):
        return [
            (self.num_atoms >= 2, f"num_atoms must be >= 2, got {self.num_atoms}"),
            (self.v_max > self.v_min, f"v_max must exceed v_min, got [{self.v_min}, {self.v_max}]"),
            (self.sigma0 >= 0, f"sigma0 must be >= 0, got {self.sigma0}"),
            (self.local_radius is None or (self.local_radius >= 1 and VIEW_ENV.get(self.view) == "mapping"),
             f"local_radius must be >= 1 (None = off) on an egocentric mapping view, got {self.local_radius} "
             f"with view={self.view!r}"),
            (not self.move_values or VIEW_ENV.get(self.view) == "mapping",
             f"move_values needs an egocentric mapping view, got view={self.view!r}"),
            (self.pose_radius is None or (self.pose_radius >= 1 and VIEW_ENV.get(self.view) == "mapping"),
             f"pose_radius must be >= 1 (None = off) on an egocentric mapping view, got {self.pose_radius} "
             f"with view={self.view!r}"),
            (not self.move_head or self.view == "egocentric_value",
             f"move_head needs view='egocentric_value', got view={self.view!r}"),
        ]


@dataclasses.dataclass(frozen=True)
class OptimiserConfig(_Part):
    """Adam on the IS-weighted TD loss (eq. 23) or the C51 loss; the target-net copy."""

    lr: float = 1e-6
    lr_final: Optional[float] = None  # None = constant lr; else cosine decay from lr to lr_final over the run's updates
    adam_eps: float = 1.5e-4
    max_grad_norm: Optional[float] = 10.0  # None = no clipping
    huber_delta: Optional[float] = None  # DDDQN only; None = squared TD error (eq. 23)
    target_update_period: int = 2000  # gradient updates between target-net copies
    # Polyak averaging: validation and the saved policy use an exponential moving average of the online
    # parameters, decaying by this factor per update (mean age 1 / (1 - policy_ema) updates); None = the
    # online parameters themselves. Training (acting, targets) always uses the online ones.
    policy_ema: Optional[float] = None

    def rules(self):
        return [
            (self.lr > 0, f"lr must be a positive finite number, got {self.lr}"),
            (self.lr_final is None or 0 <= self.lr_final <= self.lr,
             f"lr_final must be in [0, lr={self.lr}] (None = constant lr), got {self.lr_final}"),
            (self.adam_eps > 0, f"adam_eps must be > 0, got {self.adam_eps}"),
            (self.max_grad_norm is None or self.max_grad_norm > 0, f"max_grad_norm must be > 0 (None = off), got {self.max_grad_norm}"),
            (self.huber_delta is None or self.huber_delta > 0, f"huber_delta must be > 0 (None = off), got {self.huber_delta}"),
            (self.target_update_period >= 1, f"target_update_period must be >= 1, got {self.target_update_period}"),
            (self.policy_ema is None or 0 < self.policy_ema < 1,
             f"policy_ema must be in (0, 1) (None = off), got {self.policy_ema}"),
        ]


@dataclasses.dataclass(frozen=True)
class ReplayConfig(_Part):
    """agents.replay: capacity, minibatch, n-step double-Q targets, modified PER (eq. 21-22, 31)."""

    buffer_size: int = 1_500_000  # transitions (time rows x num_envs); illegal ones share their state's row
    batch_size: int = 32
    n_step: int = 3
    gamma: float = 0.99
    priority: Literal["q_normalised", "td", "loss", "uniform"] = "q_normalised"  # eq. 31 | |TD| | C51 loss | none
    alpha: float = 0.5
    beta0: float = 0.4  # IS exponent, annealed linearly to 1 over total_env_steps
    eps: float = 1e-3
    scheme: Literal["proportional", "rank"] = "proportional"  # P ~ (signal + eps)^alpha | rank^-alpha (eq. 21)
    rank_every: int = 1000  # rank scheme: gradient updates between re-rankings (a full sort)
    q_floor: float = 0.1  # |Q| floor in the eq. 31 denominator (reward units)
    mirror: bool = False  # each sampled transition mirrored by a random symmetry of the env (agents.symmetry)

    def rules(self):
        return [
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.batch_size <= self.buffer_size, f"batch_size={self.batch_size} exceeds buffer_size={self.buffer_size}"),
            (self.n_step >= 1, f"n_step must be >= 1, got {self.n_step}"),
            (0.0 <= self.gamma < 1.0, f"gamma must be in [0, 1), got {self.gamma}"),
            (self.alpha >= 0, f"priority alpha must be >= 0, got {self.alpha}"),
            (0 <= self.beta0 <= 1, f"priority beta0 must be in [0, 1], got {self.beta0}"),
            (self.eps > 0, f"priority eps must be > 0, got {self.eps}"),
            (not (self.scheme == "rank" and self.priority == "uniform"), "scheme='rank' needs a non-uniform priority"),
            (self.rank_every >= 1, f"rank_every must be >= 1, got {self.rank_every}"),
            (self.q_floor > 0, f"q_floor must be > 0, got {self.q_floor}"),
        ]


@dataclasses.dataclass(frozen=True)
class ExplorationConfig(_Part):
    """agents.exploration: eps = theta(t) / H(s) (eq. 30), theta decaying exponentially; or linear eps."""

    mode: Literal["entropy", "linear", "none"] = "entropy"
    theta0: Optional[float] = None  # None = the entropy of a fresh episode (X * Y * log 2): eps = 1 at the start
    theta_final: float = 0.01  # theta reaches theta0 * theta_final at decay_steps
    decay_steps: int = 5_000_000
    eps_start: float = 1.0  # "linear" mode only
    eps_final: float = 0.01
    off_step: Optional[int] = 5_000_000  # eps = 0 (and noisy acting off) from this env step; None = never
    noisy_acting_off: bool = True  # Rainbow: act with the mean weights once exploration is off
    demo_envs: int = 0  # the first k training envs act by the env's expert (agents.demos), not the network
    demo_horizon: int = 2  # the expert's planning horizon (the mapping env's: agents.planner)
    mirrored: bool = False  # the training envs act on Q averaged over the env's mirrors (network.mirror_acting's)

    def rules(self):
        return [
            (self.theta0 is None or self.theta0 > 0, f"theta0 must be > 0 (None = fresh-map entropy), got {self.theta0}"),
            (0 < self.theta_final <= 1, f"theta_final must be in (0, 1], got {self.theta_final}"),
            (self.decay_steps >= 1, f"decay_steps must be >= 1, got {self.decay_steps}"),
            (0 <= self.eps_final <= self.eps_start <= 1, "need 0 <= eps_final <= eps_start <= 1"),
            (self.off_step is None or self.off_step >= 1, f"off_step must be >= 1 (None = never), got {self.off_step}"),
            (self.demo_envs >= 0, f"demo_envs must be >= 0, got {self.demo_envs}"),
            (self.demo_horizon >= 1, f"demo_horizon must be >= 1, got {self.demo_horizon}"),
        ]


@dataclasses.dataclass(frozen=True)
class ScheduleConfig(_Part):
    """Timing. "env steps" count transitions summed over the `num_envs` parallel envs."""

    num_envs: int = 32
    stagger_starts: bool = False  # the envs' first episodes are cut after 1..max_steps steps (not all in step)
    total_env_steps: int = 10_000_000
    learning_starts: int = 20_000  # transitions in the buffer before the first update
    env_steps_per_update: int = 8  # replay ratio: one gradient update per this many env steps
    iterations_per_chunk: int = 250  # env-batch steps per host-loop chunk
    eval_every_env_steps: Optional[int] = 250_000  # None = no periodic validation
    eval_episodes: int = 40  # one episode per validation map (repeats if fewer maps)
    checkpoint_every_chunks: Optional[int] = 10  # None = only at the end
    keep_checkpoints: int = 2
    devices: int = 1  # XLA devices the learner splits envs, replay and each batch over (data parallel)

    def rules(self):
        a, b = self.num_envs, self.env_steps_per_update
        k = max(1, b // a) if a >= 1 and b >= 1 else 1
        return [
            (a >= 1, f"num_envs must be >= 1, got {a}"),
            (self.total_env_steps >= 1, f"total_env_steps must be >= 1, got {self.total_env_steps}"),
            (b >= 1, f"env_steps_per_update must be >= 1, got {b}"),
            (a < 1 or b < 1 or a % b == 0 or b % a == 0, f"num_envs={a} and env_steps_per_update={b} must divide one another"),
            (self.iterations_per_chunk >= 1, f"iterations_per_chunk must be >= 1, got {self.iterations_per_chunk}"),
            (self.iterations_per_chunk % k == 0,
             f"iterations_per_chunk={self.iterations_per_chunk} must be a multiple of env_steps_per_update // num_envs = {k}"),
            (self.eval_every_env_steps is None or self.eval_every_env_steps >= 1, "eval_every_env_steps must be >= 1 (None = off)"),
            (self.eval_episodes >= 1, f"eval_episodes must be >= 1, got {self.eval_episodes}"),
            (self.checkpoint_every_chunks is None or self.checkpoint_every_chunks >= 1,
             "checkpoint_every_chunks must be >= 1 (None = only at the end)"),
            (self.keep_checkpoints >= 1, "keep_checkpoints must be >= 1"),
            (self.devices >= 1, f"devices must be >= 1, got {self.devices}"),
            (self.devices < 1 or a % self.devices == 0, f"num_envs={a} must be a multiple of devices={self.devices}"),
        ]

    @property
    def updates_per_iteration(self) -> int:
        return max(1, self.num_envs // self.env_steps_per_update)

    @property
    def iterations_per_update(self) -> int:
        return max(1, self.env_steps_per_update // self.num_envs)

    @property
    def total_updates(self) -> int:
        """Gradient updates of the whole run (about: learning starts at learning_starts transitions)."""
        return max(1, (self.total_env_steps - self.learning_starts) // self.env_steps_per_update)

    @property
    def env_steps_per_chunk(self) -> int:
        return self.num_envs * self.iterations_per_chunk

    @property
    def num_chunks(self) -> int:
        """Chunks needed to reach total_env_steps (the last one may overshoot)."""
        return -(-self.total_env_steps // self.env_steps_per_chunk)


PARTS: dict[str, type] = dict(env=EnvConfig, network=NetworkConfig, optimiser=OptimiserConfig,
                              replay=ReplayConfig, exploration=ExplorationConfig, schedule=ScheduleConfig)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on: a name, a seed and the six parts (module docstring)."""

    name: str = "custom"
    seed: int = 0
    env: EnvConfig = EnvConfig()
    network: NetworkConfig = NetworkConfig()
    optimiser: OptimiserConfig = OptimiserConfig()
    replay: ReplayConfig = ReplayConfig()
    exploration: ExplorationConfig = ExplorationConfig()
    schedule: ScheduleConfig = ScheduleConfig()

    def __post_init__(self) -> None:
        problems = [p for p in (_type_problem("name", self.name, str, False), _type_problem("seed", self.seed, int, False)) if p]
        for part, cls in PARTS.items():
            if not isinstance(getattr(self, part), cls):
                problems.append(f"{part} must be a {cls.__name__}, got {getattr(self, part)!r}")
        if problems:
            raise ValueError(f"invalid TrainConfig {self.name!r}: " + "; ".join(problems))
        env, replay, schedule = self.env, self.replay, self.schedule
        rules = [
            (replay.buffer_size >= schedule.num_envs * (replay.n_step + 2),
             f"buffer_size={replay.buffer_size} must hold at least num_envs * (n_step + 2) = "
             f"{schedule.num_envs * (replay.n_step + 2)} transitions"),
            (not (replay.priority == "loss" and not self.network.rainbow), "priority='loss' needs algorithm='rainbow'"),
            (VIEW_ENV.get(self.network.view, env.kind) == env.kind,
             f"view={self.network.view!r} needs the {VIEW_ENV.get(self.network.view)} env, got kind={env.kind!r}"),
            (schedule.devices < 1 or replay.batch_size % schedule.devices == 0,
             f"batch_size={replay.batch_size} must be a multiple of devices={schedule.devices}"),
            (schedule.learning_starts >= replay.batch_size,
             f"learning_starts={schedule.learning_starts} must be >= batch_size={replay.batch_size}"),
            (schedule.learning_starts <= replay.buffer_size,
             f"learning_starts={schedule.learning_starts} exceeds buffer_size={replay.buffer_size}"),
            (self.exploration.demo_envs < schedule.num_envs,
             f"demo_envs={self.exploration.demo_envs} must leave the network some of the num_envs={schedule.num_envs}"),
            (env.kind == "mapping" or not (self.network.mirror_acting or replay.mirror or self.exploration.mirrored),
             "network.mirror_acting, replay.mirror and exploration.mirrored need the mapping env's mirrors, "
             f"got kind={env.kind!r}"),
            (self.exploration.demo_envs == 0 or schedule.devices == 1,
             f"demo_envs needs devices=1, got devices={schedule.devices}"),
        ]
        problems = [message for ok, message in rules if not ok]
        if not problems and env.kind == "mapping":
            try:
                env.params()
            except ValueError as error:
                problems.append(str(error))
        if problems:
            raise ValueError(f"invalid TrainConfig {self.name!r}: " + "; ".join(problems))

    @property
    def buffer_rows(self) -> int:
        """Time rows of the replay ring; each row holds one step of every env."""
        return self.replay.buffer_size // self.schedule.num_envs

    # ---- (de)serialisation ---------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        """A config from `to_dict` output, or from the flat dict of an older run (`agents.legacy`).

        Every problem (unknown fields, wrong types, broken rules) in one ValueError.
        """
        data = dict(data)
        if not any(isinstance(data.get(part), dict) for part in PARTS):
            data = from_legacy(data, PARTS)
        unknown = sorted(set(data) - {"name", "seed", *PARTS})
        problems = [f"unknown TrainConfig field(s): {', '.join(unknown)}"] if unknown else []
        parts = {}
        for part, part_cls in PARTS.items():
            fields = {RENAMED.get((part, name), name): value for name, value in data.get(part, {}).items()}
            known = {f.name for f in dataclasses.fields(part_cls)}
            bad = sorted(set(fields) - known)
            if bad:
                problems.append(f"unknown {part} field(s): {', '.join(bad)}")
                continue
            try:
                parts[part] = part_cls(**fields)
            except ValueError as error:
                problems.append(f"{part}: {error}")
        if problems:
            raise ValueError(f"invalid TrainConfig {data.get('name', 'custom')!r}: " + "; ".join(problems))
        return cls(name=data.get("name", "custom"), seed=data.get("seed", 0), **parts)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.from_dict(json.loads(text))
