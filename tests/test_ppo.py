"""PPO baseline: the actor-critic networks, the evaluation adapter, and (slow) a short rejax run."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.ppo import Actor, Critic, Torso, actor_policy, categorical_log_prob_entropy, legal_logits
from agents.evaluation import evaluate
from mapping_jax.env import legal_action_mask, reset
from mapping_jax.types import EnvParams
from conftest import random_bank

PARAMS = EnvParams.large(grid_shape=(10, 10, 24), n_beams=5, litter_count=10, max_steps=8)


def test_log_prob_and_entropy_closed_form():
    logits = jnp.array([[0.0, 0.0, 0.0, 0.0], [np.log(1.0), np.log(2.0), np.log(3.0), np.log(4.0)]])
    log_prob, entropy = categorical_log_prob_entropy(logits, jnp.array([2, 3]))
    p = np.array([1, 2, 3, 4]) / 10
    np.testing.assert_allclose(log_prob, [np.log(0.25), np.log(0.4)], rtol=1e-6)
    np.testing.assert_allclose(entropy, [np.log(4.0), -(p * np.log(p)).sum()], rtol=1e-6)


@pytest.mark.parametrize("torso", ["mlp", "cnn"])
def test_actor_critic_shapes_and_consistency(torso):
    obs = jax.random.uniform(jax.random.key(0), (3,) + PARAMS.obs_shape, minval=-1, maxval=1)
    actor, critic = Actor(8, torso), Critic(torso)
    actor_params = actor.init(jax.random.key(1), obs, jax.random.key(2))
    values = critic.apply(critic.init(jax.random.key(3), obs), obs)
    assert values.shape == (3,)
    action, log_prob, entropy = actor.apply(actor_params, obs, jax.random.key(4))
    assert action.shape == log_prob.shape == entropy.shape == (3,)
    again, again_entropy = actor.apply(actor_params, obs, action, method="log_prob_entropy")
    np.testing.assert_allclose(again, log_prob, rtol=1e-6)
    np.testing.assert_allclose(again_entropy, entropy, rtol=1e-6)
    same_action, same_log_prob = actor.apply(actor_params, obs, jax.random.key(4), method="action_log_prob")
    np.testing.assert_array_equal(same_action, action)  # same key, same sample
    features = Torso(torso).apply(Torso(torso).init(jax.random.key(5), obs), obs)
    assert features.shape == (3, {"mlp": 64, "cnn": 256}[torso])


def test_unknown_torso_is_rejected():
    with pytest.raises(ValueError, match="torso"):
        Critic("rnn").init(jax.random.key(0), jnp.zeros((1,) + PARAMS.obs_shape))


def test_legal_logits():
    logits = jnp.array([5.0, 1.0, 2.0])
    np.testing.assert_array_equal(legal_logits(logits, jnp.array([False, True, True])), [-jnp.inf, 1.0, 2.0])
    np.testing.assert_array_equal(legal_logits(logits, jnp.zeros(3, bool)), logits)  # nothing legal: unchanged


def test_actor_policy_only_takes_legal_actions():
    """In a corner most moves leave the map; the policy never requests one, sampled or greedy."""
    maps = random_bank(PARAMS, n=2)
    actor = Actor(PARAMS.n_actions, "mlp")
    obs = jnp.zeros((1,) + PARAMS.obs_shape)
    network_params = jax.jit(actor.init)(jax.random.key(0), obs, jax.random.key(1))
    for greedy in (False, True):
        policy = actor_policy(actor, network_params, greedy=greedy)
        results = evaluate(policy, PARAMS, maps, episodes=3, steps=6, start=(0, 0))
        assert not results.collisions.any()
        assert len({tuple(p) for p in results.positions[0]}) > 1  # it moves
    # Greedy is the argmax of the logits over the legal actions.
    obs0, state = jax.jit(lambda k: reset(k, PARAMS, maps))(jax.random.key(2))
    act = jax.jit(lambda k, o, s: actor_policy(actor, network_params, greedy=True).act(k, o, s, (), PARAMS)[0])
    logits = jax.jit(lambda p, o: actor.apply(p, o, method=Actor.logits))(network_params, obs0[None])[0]
    legal = legal_action_mask(state, PARAMS)
    assert int(act(jax.random.key(3), obs0, state)) == int(jnp.argmax(jnp.where(legal, logits, -jnp.inf)))


@pytest.mark.slow
def test_rejax_ppo_trains_through_the_adapter_and_evaluates(tmp_path):
    """rejax's PPO on the gymnax env, a few thousand steps, then the protocol on held-out maps."""
    pytest.importorskip("rejax")
    from experiments import train_ppo
    from mapping_jax.gymnax_env import UnderwaterMapping

    train_maps, val_maps = random_bank(PARAMS, n=3, seed=0), random_bank(PARAMS, n=2, seed=1)
    env = UnderwaterMapping(PARAMS, train_maps, step_api="five")
    algo, actor = train_ppo.make_ppo(env, "mlp", chunk=1024, num_envs=16, num_minibatches=4)
    ts, records = train_ppo.train(algo, jax.random.key(0), minutes=60, max_steps=3072, log=lambda _: None)
    assert [r["steps"] for r in records] == [1024, 2048, 3072]
    before = actor.init(jax.random.key(0), jnp.zeros((1,) + PARAMS.obs_shape), jax.random.key(0))
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), ts.actor_ts.params, before)
    assert any(jax.tree.leaves(changed))  # the weights moved
    results = train_ppo.evaluate_actor(actor, ts.actor_ts.params, PARAMS, val_maps, episodes=2)
    assert [r.name for r in results] == ["ppo", "ppo greedy+breaker"]
    assert all(r.steps == 400 and not r.collisions.any() for r in results)
    rows = train_ppo.summary_rows(results)
    assert set(rows["ppo"]) == {"after_50", "at_350", "at_400"}
    json.dumps(rows)
    with pytest.raises(ValueError, match="multiple"):
        train_ppo.make_ppo(env, "mlp", chunk=1000, num_envs=16, num_minibatches=4)
