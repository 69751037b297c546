"""A trained run's first move from the map centre beside the planner's, on the 40 held-out maps.

    python -m experiments.first_moves runs/final/cpu_value_2h_s0 [--horizon 4]

At the first state of each validation episode (centre start, nothing mapped
yet) it prints how often the run's greedy move (the best legal Q-value, noise
off) is the horizon-H planner's (`agents.planner.planner_scores`), and how far
apart the run's Q-values are: the median gap between the best two legal moves
and between the best and the worst. A diagnostic of where the learner's early
gap to the planner comes from (results/study.md).
"""

from __future__ import annotations

import argparse
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mapping_jax.cli import exit_with_error


def first_moves(q_fn: Callable[[jax.Array], jax.Array], params, heights: jax.Array, horizon: int,
                discount: float = 0.9) -> dict[str, np.ndarray]:
    """Per map of `heights` (N, X, Y): the greedy move of `q_fn` (obs -> (A,) Q) and the planner's at the centre
    start, and the gaps of the Q-values over the legal moves (best - second, best - worst)."""
    from agents.planner import planner_policy, planner_scores
    from mapping_jax.env import init_state, legal_action_mask, start_position
    from mapping_jax.litter import place_litter
    from mapping_jax.observation import observe

    def one(i):
        key = jax.random.key(0)
        state = init_state(heights[i], place_litter(key, heights[i], params), start_position(key, params), params,
                           i, jnp.int32(0))
        legal = legal_action_mask(state, params)
        q = jnp.where(legal, q_fn(observe(state, params)), -jnp.inf)
        scores = planner_scores(state, planner_policy(horizon, discount).init(key, state, params), params, horizon,
                                discount)
        ascending = jnp.sort(q)  # illegal moves (-inf) first
        best, second, worst = ascending[-1], ascending[-2], jnp.min(jnp.where(legal, q, jnp.inf))
        return jnp.argmax(q), jnp.argmax(scores), best - second, best - worst

    learner, planner, gap, spread = jax.jit(lambda: jax.lax.map(one, jnp.arange(heights.shape[0])))()
    return dict(learner=np.asarray(learner), planner=np.asarray(planner), gap=np.asarray(gap),
                spread=np.asarray(spread))


def main(argv: list[str] | None = None) -> dict[str, np.ndarray]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a trained run directory (mapping env)")
    parser.add_argument("--horizon", type=int, default=4, help="the planner's horizon")
    args = parser.parse_args(argv)
    from agents.runs import greedy_q, load_run, validation_maps

    try:
        config, network, variables = load_run(args.run)
    except (FileNotFoundError, ValueError) as error:
        exit_with_error(str(error))
    if config.env.kind != "mapping":
        exit_with_error(f"{args.run} trained on the {config.env.kind} env; first moves need the mapping env")
    bank = validation_maps(config)
    q = greedy_q(config, network)
    result = first_moves(lambda obs: q(variables, obs[None])[0], config.env.eval_params(), bank.heights,
                         args.horizon)
    n = len(result["learner"])
    same = int((result["learner"] == result["planner"]).sum())
    print(f"first move from the centre, {n} validation maps: the planner:{args.horizon}'s on {same}; "
          f"Q gap best - second (median) {np.median(result['gap']):.3f}, best - worst {np.median(result['spread']):.3f}")
    return result


if __name__ == "__main__":
    main()
