"""Configuration and state of the underwater-mapping environment.

`EnvParams` is the static configuration (a frozen, hashable dataclass: pass it
as a static argument to `jax.jit`). `EnvState` is the dynamic state, a pytree
that `jax.vmap` batches and `lax.scan` carries.

Grid conventions (paper, section 2): the operating area is an X x Y x Z voxel
grid with integer voxel centres. Cell (i, j) has seafloor height H[i, j] in
0..Z-1 and voxel (i, j, k) is seafloor iff k <= H[i, j] (2.5D map). Litter lies
on the surface voxel (i, j, H[i, j]) of cells with m[i, j] = 1.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import chex
import numpy as np
from flax import struct

ActionSet = Literal["planar4", "planar8", "full"]
CollisionMode = Literal["terminate", "forbid"]
StartMode = Literal["random", "centre"]


def entropy_threshold_logodds(h_max: float) -> float:
    """|log-odds| at which the binary entropy (nats) falls to `h_max`.

    h(b) <= h_max  <=>  |logit(b)| >= returned value. Solved by bisection in
    float64 once, so the env compares log-odds exactly instead of entropies.
    """
    if not 0.0 < h_max < math.log(2.0):
        raise ValueError(f"entropy_threshold must be in (0, log 2), got {h_max}")

    def entropy(lam: float) -> float:
        b = 1.0 / (1.0 + math.exp(-lam))
        return -(b * math.log(b) + (1.0 - b) * math.log1p(-b))

    lo, hi = 0.0, 60.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if entropy(mid) > h_max else (lo, mid)
    return hi


MAX_GRID_SIZE = 256  # per axis: far above the paper's 32, far below what exhausts memory
TUPLE_FIELDS = ("grid_shape", "ray_accuracy", "litter_layer_probability")


def _is_int(value: Any) -> bool:
    """A true integer (Python or NumPy), not a bool and not an integral float."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    """A real number (int or float, Python or NumPy), not a bool; NaN and inf included."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _in(value: float, low: float, high: float, low_open: bool = True, high_open: bool = False) -> bool:
    """low < value <= high (or with closed/open ends as asked); False for NaN."""
    above = value > low if low_open else value >= low
    below = value < high if high_open else value <= high
    return bool(above and below)


def _problems(p: "EnvParams") -> list[str]:
    """Every problem of an EnvParams, each naming its field; [] if it is valid."""
    problems: list[str] = []

    def integer(name: str, low: int, high: int | None = None, what: str = "") -> bool:
        value = getattr(p, name)
        bound = f"{low}..{high}" if high is not None else f">= {low}"
        if not _is_int(value) or value < low or (high is not None and value > high):
            problems.append(f"{name} must be an integer {bound}{what}, got {value!r}")
            return False
        return True

    def real(name: str, ok, range_text: str) -> bool:
        value = getattr(p, name)
        if not _is_real(value) or not ok(float(value)):
            problems.append(f"{name} must be a number in {range_text}, got {value!r}")
            return False
        return True

    def numbers(name: str, ok, range_text: str, odd: bool = False) -> bool:
        value = getattr(p, name)
        if not isinstance(value, tuple) or not value or not all(_is_real(v) for v in value):
            problems.append(f"{name} must be a non-empty tuple of numbers, got {value!r}")
            return False
        if odd and len(value) % 2 == 0:
            problems.append(f"{name} needs an odd number of rays, got {len(value)}")
        if not all(ok(float(v)) for v in value):
            problems.append(f"{name} values must be in {range_text}, got {value!r}")
            return False
        return True

    def choice(name: str, options: tuple[str, ...]) -> None:
        value = getattr(p, name)
        if not isinstance(value, str) or value not in options:
            problems.append(f"{name} must be {', '.join(options[:-1])} or {options[-1]}, got {value!r}")

    grid = p.grid_shape
    grid_ok = (isinstance(grid, tuple) and len(grid) == 3 and all(_is_int(v) for v in grid)
               and all(2 <= v <= MAX_GRID_SIZE for v in grid))
    if not grid_ok:
        problems.append(f"grid_shape must be three integer sizes (X, Y, Z) in 2..{MAX_GRID_SIZE}, got {grid!r}")
    if integer("n_beams", 1) and p.n_beams % 2 == 0:
        problems.append(f"n_beams must be odd and positive, got {p.n_beams}")
    rays_ok = numbers("ray_accuracy", lambda c: _in(c, 0.5, 1.0), "(0.5, 1]", odd=True)
    psi_ok = real("decay_psi", lambda v: _in(v, 0.0, 1.0), "(0, 1]")
    real("fan_deg", lambda v: _in(v, 0.0, 180.0, high_open=True), "(0, 180) degrees")
    real("opening_deg", lambda v: _in(v, 0.0, 180.0, high_open=True), "(0, 180) degrees")
    range_ok = integer("sensor_range", 1, MAX_GRID_SIZE)
    integer("samples_per_voxel", 1, 64)
    if rays_ok and psi_ok and range_ok and max(p.ray_accuracy) * p.decay_psi**p.sensor_range <= 0.5:
        problems.append("ray_accuracy, decay_psi, sensor_range: the accuracy psi^range * C_l must stay above 0.5 "
                        "or measurements carry no information")
    if grid_ok:
        integer("altitude", 1, grid[2] - 1, what=" (1..Z-1)")
        integer("litter_count", 1, grid[0] * grid[1], what=" (1..X*Y)")
    choice("action_set", ("planar4", "planar8", "full"))
    choice("collision_mode", ("terminate", "forbid"))
    choice("start", ("random", "centre"))
    integer("max_steps", 1)
    numbers("litter_layer_probability", lambda v: _in(v, 0.0, 1.0, low_open=False), "[0, 1]")
    real("litter_divisor", lambda v: v > 0, "(0, inf] (inf switches the term off)")
    real("entropy_divisor", lambda v: v > 0, "(0, inf] (inf switches the term off)")
    real("collision_penalty", lambda v: _in(v, -math.inf, 0.0), "(-inf, 0] (a penalty, finite)")
    real("belief_threshold", lambda v: _in(v, 0.5, 1.0, high_open=True), "(0.5, 1)")
    real("entropy_threshold", lambda v: _in(v, 0.0, math.log(2.0), high_open=True), "(0, log 2)")
    integer("breaker_window", 1)
    return problems


@dataclasses.dataclass(frozen=True)
class EnvParams:
    """Static environment configuration. Units: voxels, degrees, steps.

    Use the presets `EnvParams.small()` and `EnvParams.large()` for the
    paper's two settings (section 5.1 and 5.2); override fields with
    `dataclasses.replace(params, field=value)`.
    """

    grid_shape: tuple[int, int, int] = (32, 32, 24)  # (X, Y, Z) voxels
    n_beams: int = 15  # K, odd
    ray_accuracy: tuple[float, ...] = (0.9, 0.95, 0.9)  # C_l, one per ray of a beam (L = len), odd
    decay_psi: float = 0.99  # psi in eq. 7, accuracy decay per voxel of distance
    fan_deg: float = 82.0  # overall across-track angle covered by the K beams
    opening_deg: float = 20.0  # along-track opening angle of one beam
    sensor_range: int = 11  # voxels along the ray
    samples_per_voxel: int = 3  # u: ray-marching steps per voxel
    altitude: int = 14  # flight altitude (z of the agent at reset)
    action_set: ActionSet = "planar8"
    max_steps: int = 400  # truncation horizon
    litter_count: int = 63
    litter_layer_probability: tuple[float, ...] = (0.60, 0.43, 0.30, 0.21, 0.14, 0.10, 0.07)
    litter_divisor: float = 1.0  # l in eq. 26: R_L = newly labelled litter cells / l
    entropy_divisor: float = 25.0  # h in eq. 27: R_H = newly discovered cells / h; math.inf switches it off
    collision_penalty: float = -1.0  # R_C in eq. 28
    collision_mode: CollisionMode = "forbid"
    start: StartMode = "random"  # where reset puts the agent (at `altitude`)
    belief_threshold: float = 0.999  # b >= this: cell labelled litter (set L)
    entropy_threshold: float = 0.001  # h <= this (nats): cell discovered (set D)
    breaker_window: int = 22  # positions kept for the oscillation breaker (section 5.2)

    def __post_init__(self) -> None:
        for name in TUPLE_FIELDS:  # lists and arrays become tuples, so the params stay hashable
            value = getattr(self, name)
            if isinstance(value, (list, np.ndarray)):
                object.__setattr__(self, name, tuple(np.asarray(value).tolist()))
        problems = _problems(self)
        if problems:
            raise ValueError("invalid EnvParams: " + "; ".join(problems))

    # ---- presets -----------------------------------------------------------
    @classmethod
    def small(cls, **overrides) -> "EnvParams":
        """Section 5.1: 27x27x24, 15 beams x 5 rays, 4 planar actions, 800 steps."""
        base = dict(
            grid_shape=(27, 27, 24),
            ray_accuracy=(0.83, 0.9, 0.95, 0.9, 0.83),
            action_set="planar4",
            max_steps=800,
            litter_divisor=10.0,
            entropy_divisor=100.0,
        )
        return cls(**{**base, **overrides})

    @classmethod
    def large(cls, **overrides) -> "EnvParams":
        """Section 5.2: 32x32x24, 15 beams x 3 rays, 8 planar actions, 400 steps."""
        base = dict(
            grid_shape=(32, 32, 24),
            ray_accuracy=(0.9, 0.95, 0.9),
            action_set="planar8",
            max_steps=400,
            litter_divisor=1.0,
            entropy_divisor=25.0,
        )
        return cls(**{**base, **overrides})

    @classmethod
    def preset(cls, name: str, **overrides) -> "EnvParams":
        if name not in ("small", "large"):
            raise ValueError(f"unknown preset {name!r}; choose 'small' or 'large'")
        return getattr(cls, name)(**overrides)

    # ---- derived quantities ------------------------------------------------
    @property
    def rays_per_beam(self) -> int:
        return len(self.ray_accuracy)

    @property
    def n_rays(self) -> int:
        return self.n_beams * self.rays_per_beam

    @property
    def height_range(self) -> tuple[int, int]:
        """Heights a map may use so every surface cell is in sensor range.

        From `altitude` the straight-down ray reaches level altitude - range
        (its last sample is at distance `sensor_range`), and the agent must
        fly above the floor, so heights lie in [altitude - range, altitude - 1].
        """
        return max(0, self.altitude - self.sensor_range), self.altitude - 1

    @property
    def litter_logodds(self) -> float:
        """log(b / (1 - b)) at `belief_threshold`: b >= thr <=> log-odds >= this."""
        return math.log(self.belief_threshold / (1.0 - self.belief_threshold))

    @property
    def discovered_logodds(self) -> float:
        """h <= entropy_threshold <=> |log-odds| >= this."""
        return entropy_threshold_logodds(self.entropy_threshold)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """(X + 2, Y + 2, 5): channels last, one padding cell on each border."""
        x, y, _ = self.grid_shape
        return (x + 2, y + 2, 5)

    @property
    def n_actions(self) -> int:
        return {"planar4": 4, "planar8": 8, "full": 12}[self.action_set]


@struct.dataclass
class EnvState:
    """Dynamic state of one environment. Shapes for one env; vmap adds a batch axis."""

    heights: chex.Array  # (X, Y) int32, seafloor height H in 0..Z-1
    litter: chex.Array  # (X, Y) bool, ground-truth litter mask m
    belief: chex.Array  # (X, Y) float32, log-odds of litter, 0 = prior b = 0.5
    labelled: chex.Array  # (X, Y) bool, set L of eq. 26 (cells already paid as litter)
    discovered: chex.Array  # (X, Y) bool, set D of eq. 27 (cells already paid as discovered)
    position: chex.Array  # (3,) int32, P_T voxel coordinates (x, y, z)
    rotation: chex.Array  # (3, 3) int32, P_R, a signed permutation (90-degree rotations)
    step: chex.Array  # () int32, steps taken in this episode
    entropy_sum: chex.Array  # () float32, sum of cell entropies (nats) of the belief
    n_found: chex.Array  # () int32, cells with b >= threshold that are litter (true positives)
    n_false: chex.Array  # () int32, cells with b >= threshold that are not litter
    n_labelled: chex.Array  # () int32, |L|
    n_discovered: chex.Array  # () int32, |D|
    position_history: chex.Array  # (breaker_window, 3) int32, most recent first; -1 = empty
    map_id: chex.Array  # () int32, index of the map in its bank (-1 for generated maps)
    augmentation: chex.Array  # () int32, dihedral transform 0..7 applied to that map


@struct.dataclass
class StepNoise:
    """Every random draw one step uses, so a step is a deterministic function of it.

    `mapping_jax.env.draw_noise(key, params)` makes one; the NumPy reference
    step takes the same object, which is how the two are compared exactly.
    """

    sensor_uniform: chex.Array  # (K, L) float32 in [0, 1): ray k,l is correct iff u < c_kl
    fallback_uniform: chex.Array  # () float32 in [0, 1): picks the random legal action in forbid mode


