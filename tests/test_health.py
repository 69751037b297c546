"""Long random rollouts stay finite and consistent (experiments.bench_finite runs 10^7 steps)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from experiments.bench_finite import ENTROPY_TOLERANCE, PROBLEMS, health_rollout, map_source, step_problems
from mapping_jax import env
from mapping_jax.types import EnvParams


def test_the_checks_see_each_kind_of_damage():
    params = EnvParams.large()
    obs, state = jax.jit(lambda key: env.reset(key, params, map_source(params, "real")))(jax.random.key(0))
    reward = jnp.float32(0.0)
    problems = jax.jit(step_problems, static_argnums=3)  # one compile, not one per op and call
    clean = problems(obs, state, reward, params)
    assert not any(bool(clean[p]) for p in PROBLEMS) and float(clean["entropy_gap"]) < ENTROPY_TOLERANCE
    assert bool(problems(obs, state.replace(belief=state.belief.at[3, 4].set(jnp.nan)), reward, params)["non_finite"])
    assert bool(problems(obs, state, jnp.float32(jnp.inf), params)["non_finite"])
    assert bool(problems(obs.at[0, 0, 2].set(1.5), state, reward, params)["obs_outside_box"])
    assert bool(problems(obs, state.replace(n_discovered=state.n_discovered + 1), reward, params)["count_mismatch"])
    gap = problems(obs, state.replace(entropy_sum=state.entropy_sum - 2.0), reward, params)["entropy_gap"]
    assert float(gap) == pytest.approx(2.0, abs=ENTROPY_TOLERANCE)


def test_short_random_rollouts_are_finite_and_consistent():
    params = EnvParams.large(max_steps=40)  # several episodes (and auto-resets) per env
    result = health_rollout(params, map_source(params, "real"), batch=4, n_steps=100)
    assert result["episodes"] >= 4 * 2 and result["steps"] == 400
    assert {p: result[p] for p in PROBLEMS} == {p: 0 for p in PROBLEMS}
    assert result["entropy_gap"] < ENTROPY_TOLERANCE


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["large", "small"])
@pytest.mark.parametrize("maps", ["real", "generated"])
def test_long_random_rollouts_are_finite_and_consistent(preset, maps):
    params = EnvParams.preset(preset)
    result = health_rollout(params, map_source(params, maps), batch=64, n_steps=2_000)
    assert {p: result[p] for p in PROBLEMS} == {p: 0 for p in PROBLEMS} and result["entropy_gap"] < ENTROPY_TOLERANCE
