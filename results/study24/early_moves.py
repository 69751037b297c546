"""Where cpu_mirror's four seeds and the horizon-4 planner go in the first 40 steps (round 24, results/study.md).

    python results/study24/early_moves.py      # from the repository root, about 6 minutes on 2 cores

README protocol (large preset, the 40 held-out maps, seed 0, centre start,
collisions forbidden; the learner acting mirrored with the oscillation
breaker). Per step, the mean over maps of: litter found, distance from the
start (cells), seafloor height under the agent minus the map's mean height
(negative: deeper) and distinct cells visited
(the agent's altitude stays at its start in this preset).
"""
import numpy as np
from mapping_jax.types import EnvParams
from experiments.evaluate import load_agent, resolve_maps
from agents.evaluation import evaluate

T = 40
params = EnvParams.preset("large")
maps = resolve_maps("validation", params)
runs = [f"results/study23/mh_deep_mirror_s{s}" for s in range(3)] + ["results/study24/mh_deep_mirror_s3"]
agents = {f"cpu_mirror s{i}": (load_agent(r, params, mirror=True), params) for i, r in enumerate(runs)}
lit = EnvParams.preset("large", entropy_divisor=float("inf"))
agents["planner:4"] = (load_agent("planner:4", params), params)
agents["planner:4 litter-only"] = (load_agent("planner:4", lit), lit)

def stats(r):
    pos = r.positions  # (E, T+1, 3)
    xy = pos[..., :2].astype(float)
    dist = np.linalg.norm(xy - xy[:, :1], axis=-1)  # from the start
    e = np.arange(r.episodes)[:, None]
    ground = r.heights[e, pos[..., 0], pos[..., 1]]  # seafloor height under the agent
    rel = ground - r.heights.reshape(r.episodes, -1).mean(1)[:, None]  # below the map's mean: negative
    visited = np.array([[len({tuple(p) for p in pos[i, :t + 1, :2]}) for t in range(T + 1)] for i in range(r.episodes)])
    return dict(found=r.litter_found.mean(0), dist=dist.mean(0), rel=rel.mean(0), cells=visited.mean(0))

out = {}
for name, (policy, p) in agents.items():
    out[name] = stats(evaluate(policy, p, maps, 40, T, 0))
learner = {k: np.mean([out[f"cpu_mirror s{i}"][k] for i in range(4)], 0) for k in ("found", "dist", "rel", "cells")}
rows = {"cpu_mirror (4 seeds)": learner, "planner:4": out["planner:4"], "planner:4 litter-only": out["planner:4 litter-only"]}
for k in ("found", "dist", "rel", "cells"):
    print(f"\n{k}: " + " | ".join(f"@{t}" for t in (5, 10, 15, 20, 25, 30, 35, 40)))
    for name, s in rows.items():
        print(f"  {name:24s} " + " | ".join(f"{s[k][t]:6.2f}" for t in (5, 10, 15, 20, 25, 30, 35, 40)))
