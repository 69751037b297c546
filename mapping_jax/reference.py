"""Plain NumPy reference of one environment step, written the way the paper describes it.

Loops over beams, rays and marching samples, float64 geometry, probability-free
log-odds bookkeeping per ray. It shares nothing with the JAX step except the
configuration and the random draws (`StepNoise`), so tests can check the JAX
step against it exactly, and `experiments/bench_env.py` uses it as the baseline.
It works on one unbatched state with NumPy leaves and returns a new one.
"""

from __future__ import annotations

import math

import numpy as np

from mapping_jax.types import EnvParams, EnvState, StepNoise


def _rotation(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _actions(action_set: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rows of the action matrix: (translation in agent frame, rotation change)."""
    eye = np.eye(3, dtype=np.int64)
    straight = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)]
    if action_set == "planar4":
        return [(np.array(t), eye) for t in straight]
    if action_set == "planar8":
        diagonal = [(1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]
        return [(np.array(t), eye) for t in straight + diagonal]
    rows = [(np.array(t), eye) for t in straight + [(0, 0, 1), (0, 0, -1)]]
    for axis in "xyz":
        for sign in (1, -1):
            rows.append((np.zeros(3, np.int64), np.rint(_rotation(axis, sign * math.pi / 2)).astype(np.int64)))
    return rows


def _legal(heights: np.ndarray, position: np.ndarray, params: EnvParams) -> bool:
    x, y, z = (int(v) for v in position)
    size_x, size_y, size_z = params.grid_shape
    if not (0 <= x < size_x and 0 <= y < size_y and 0 <= z < size_z):
        return False
    return z > heights[x, y]


def _entropy(logodds: float) -> float:
    """Eq. 10 in nats, written for |log-odds| so it never overflows."""
    t = math.exp(-abs(logodds))  # = min(b, 1 - b) / max(b, 1 - b)
    return math.log1p(t) + abs(logodds) * t / (1.0 + t)


def reference_step(state: EnvState, action: int, noise: StepNoise, params: EnvParams):
    """One step on NumPy data. Returns (state, reward, terminated, truncated, info)."""
    heights, litter = np.asarray(state.heights), np.asarray(state.litter)
    belief = np.array(state.belief, np.float32)
    labelled, discovered = np.array(state.labelled), np.array(state.discovered)
    position, rotation = np.array(state.position, np.int64), np.array(state.rotation, np.int64)
    actions = _actions(params.action_set)

    def target(a: int) -> tuple[np.ndarray, np.ndarray]:
        move, turn = actions[a]
        return position + rotation @ move, rotation @ turn

    legal = [_legal(heights, target(a)[0], params) for a in range(len(actions))]
    requested_legal = legal[action]
    taken, moves, terminated, penalty = action, requested_legal, False, 0.0
    if not requested_legal:
        if params.collision_mode == "forbid":
            legal_ids = [a for a in range(len(actions)) if legal[a]]
            if legal_ids:
                rank = min(int(math.floor(float(noise.fallback_uniform) * len(legal_ids))), len(legal_ids) - 1)
                taken, moves = legal_ids[rank], True
        else:
            terminated, penalty = True, params.collision_penalty
    if moves:
        position, rotation = target(taken)

    # Sensor: march every ray of every beam in fixed steps of 1/u voxel.
    size_x, size_y, size_z = params.grid_shape
    separation = math.radians(params.fan_deg) / params.n_beams
    delta = math.radians(params.opening_deg) / params.rays_per_beam
    n_samples = params.sensor_range * params.samples_per_voxel + 1
    increments: list[tuple[int, int, float]] = []
    for k in range(params.n_beams if moves else 0):  # a collision senses nothing
        beam = _rotation("x", (k - (params.n_beams - 1) / 2) * separation)
        for l in range(params.rays_per_beam):
            ray = beam @ _rotation("y", (l - (params.rays_per_beam - 1) / 2) * delta)
            direction = rotation @ ray @ np.array([0.0, 0.0, -1.0])
            for n in range(n_samples):
                a = n / params.samples_per_voxel
                i, j, h = (int(v) for v in np.rint(position + a * direction))
                if not (0 <= i < size_x and 0 <= j < size_y and 0 <= h < size_z):
                    break  # the ray left the map
                if h <= heights[i, j]:  # first sample in the seafloor ends the ray
                    if h == heights[i, j]:  # the voxel above is water: a surface hit
                        c = params.decay_psi**a * params.ray_accuracy[l]  # eq. 7
                        correct = noise.sensor_uniform[k, l] < np.float32(c)
                        z = litter[i, j] if correct else not litter[i, j]  # eq. 8
                        step_size = float(np.float32(math.log(c / (1.0 - c))))  # eq. 9 in log-odds
                        increments.append((i, j, step_size if z else -step_size))
                    break

    old = belief.copy()
    for i, j, d in increments:
        belief[i, j] += np.float32(d)
    litter_threshold = np.float32(params.litter_logodds)
    discovered_threshold = np.float32(params.discovered_logodds)
    n_found, n_false = int(state.n_found), int(state.n_false)
    new_labelled = new_discovered = 0
    entropy_sum = float(state.entropy_sum)
    for i, j in sorted({(i, j) for i, j, _ in increments}):
        was, now = old[i, j] >= litter_threshold, belief[i, j] >= litter_threshold
        if litter[i, j]:
            n_found += int(now) - int(was)
        else:
            n_false += int(now) - int(was)
        if now and not labelled[i, j]:
            labelled[i, j] = True
            new_labelled += 1
        if abs(belief[i, j]) >= discovered_threshold and not discovered[i, j]:
            discovered[i, j] = True
            new_discovered += 1
        entropy_sum += _entropy(float(belief[i, j])) - _entropy(float(old[i, j]))

    reward = new_labelled / params.litter_divisor + new_discovered / params.entropy_divisor + penalty
    step_count = int(state.step) + 1
    history = np.concatenate([position[None], np.asarray(state.position_history)[:-1]])
    new_state = state.replace(
        belief=belief,
        labelled=labelled,
        discovered=discovered,
        position=position.astype(np.int32),
        rotation=rotation.astype(np.int32),
        step=np.int32(step_count),
        entropy_sum=np.float32(entropy_sum),
        n_found=np.int32(n_found),
        n_false=np.int32(n_false),
        n_labelled=np.int32(int(state.n_labelled) + new_labelled),
        n_discovered=np.int32(int(state.n_discovered) + new_discovered),
        position_history=history.astype(np.int32),
    )
    truncated = step_count >= params.max_steps and not terminated
    info = {"collision": not requested_legal, "action_taken": taken, "litter_found": n_found}
    return new_state, float(reward), terminated, truncated, info
