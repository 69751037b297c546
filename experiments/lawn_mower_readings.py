"""Three readings of the paper's lawn mower on Table 1's maps: which one gives the paper's row?

    python -m experiments.lawn_mower_readings

The paper's mower "goes once through the whole map" from (x = 0, y = 1) with
legs three cells apart (section 5). Ours (`agents.policies.lawn_mower`)
sweeps once, legs along x, then goes back and forth along its last row. Two
other readings: after the sweep it retraces its path, over and over; or its
legs run along y (along the beam fan, so that the 3-cell spacing matches the
narrow along-track footprint). Each is evaluated with the README protocol on
the held-out maps of both Table 1 maps (same litter and noise, seed 0) and
printed as one markdown table beside the paper's numbers.
"""

from __future__ import annotations

import numpy as np

from agents.policies import MINUS_X, MINUS_Y, PLUS_X, PLUS_Y, Policy, blind_policy, lawn_mower, lawn_mower_plan

INVERSE = {PLUS_X: MINUS_X, MINUS_X: PLUS_X, PLUS_Y: MINUS_Y, MINUS_Y: PLUS_Y}
SWAP_AXES = {PLUS_X: PLUS_Y, MINUS_X: MINUS_Y, PLUS_Y: PLUS_X}
MAPS = (("small", "dddqn_small"), ("large", "rainbow_large"))  # Table 1's maps and a preset of each


def readings(params) -> dict[str, Policy]:
    """{description: Policy} of the three readings on the grid of `params` (ours first)."""
    size_x, size_y, _ = params.grid_shape
    plan, _ = lawn_mower_plan(size_x, size_y)
    back = np.array([INVERSE[int(a)] for a in plan[::-1]])
    swapped, idle = lawn_mower_plan(size_y, size_x)  # the plan on the transposed grid, then its axes swapped
    along_y, idle_y = (np.array([SWAP_AXES[int(a)] for a in p]) for p in (swapped, idle))
    return {
        "ours: one sweep, then back and forth along the last row": lawn_mower(params),
        "one sweep, then retracing its path, over and over": blind_policy(
            plan, np.concatenate([back, plan]), "corner", "retrace"),
        "legs along y (along the beam fan) from (1, 0), then back and forth": blind_policy(
            along_y, idle_y, (1, 0), "along_y"),
    }


def main() -> None:
    from agents.evaluation import evaluate
    from agents.presets import get_config
    from agents.runs import validation_maps
    from experiments.table1 import PAPER

    rows: dict[str, list[str]] = {}
    header = "| lawn mower |"
    for map_name, preset in MAPS:
        config = get_config(preset)  # a blind mower: the rewards do not change what it does
        validation = validation_maps(config)
        params = config.env.eval_params()
        header += f" {map_name} @50 | {map_name} @{params.max_steps} |"
        for name, policy in readings(params).items():
            results = evaluate(policy, params, validation, episodes=40, seed=0)
            rows.setdefault(name, []).extend(f"{results.row(t)['mean']:.1f}" for t in (50, results.steps))
    rows["paper"] = [f"{v}" for map_name, _ in MAPS for v in PAPER[(map_name, "LM")]]
    print(header + "\n|---|---|---|---|---|")
    for name, cells in rows.items():
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
