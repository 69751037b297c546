"""Tests for agents.losses against hand computations and numpy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from agents import losses


def test_double_q_td_error_by_hand():
    q_tm1 = jnp.array([[1.0, 2.0, 3.0], [0.5, -1.0, 0.0]])
    a_tm1 = jnp.array([2, 1])
    r_t = jnp.array([1.0, -1.0])
    discount_t = jnp.array([0.9, 0.0])  # second transition is terminal
    q_t_online = jnp.array([[0.0, 5.0, 1.0], [3.0, 0.0, 0.0]])  # argmax: 1 and 0
    q_t_target = jnp.array([[10.0, 2.0, 30.0], [7.0, 8.0, 9.0]])  # max would be 2 and 2
    td, target = losses.double_q_td_error(q_tm1, a_tm1, r_t, discount_t, q_t_online, q_t_target)
    np.testing.assert_allclose(target, [1.0 + 0.9 * 2.0, -1.0], rtol=1e-6)
    np.testing.assert_allclose(td, [2.8 - 3.0, -1.0 - (-1.0)], atol=1e-6)

    # The target carries no gradient; d td / d q_tm1 is -1 at the taken action.
    grad = jax.grad(lambda q: losses.double_q_td_error(q, a_tm1, r_t, discount_t, q_t_online, q)[0].sum())(q_tm1)
    np.testing.assert_array_equal(grad, [[0, 0, -1], [0, -1, 0]])


def test_weighted_td_loss_matches_eq23_and_huber():
    rng = np.random.default_rng(0)
    td, w = rng.normal(size=16) * 3, rng.uniform(size=16)
    np.testing.assert_allclose(losses.weighted_td_loss(jnp.asarray(td), jnp.asarray(w)), np.mean(w * td**2), rtol=1e-5)
    kappa = 1.0
    huber = np.where(np.abs(td) <= kappa, 0.5 * td**2, kappa * (np.abs(td) - 0.5 * kappa))
    np.testing.assert_allclose(
        losses.weighted_td_loss(jnp.asarray(td), jnp.asarray(w), huber_delta=kappa), np.mean(w * huber), rtol=1e-5
    )
    # weights are constants: the gradient w.r.t. td is 2 w td / B, none flows into w
    g_td, g_w = jax.grad(losses.weighted_td_loss, argnums=(0, 1))(jnp.asarray(td, jnp.float32), jnp.asarray(w, jnp.float32))
    np.testing.assert_allclose(g_td, 2 * w * td / 16, rtol=1e-5)
    np.testing.assert_array_equal(g_w, 0.0)


def test_priority_signal_eq31_with_floor():
    td = jnp.array([1.0, -2.0, 0.5, 0.5])
    q = jnp.array([2.0, -4.0, 0.0, 1e-5])
    item_loss = jnp.array([3.0, 1.0, 2.0, 4.0])
    signal = lambda kind: np.asarray(losses.priority_signal(kind, td, q, item_loss, q_floor=0.1))
    np.testing.assert_allclose(signal("q_normalised"), [0.5, 0.5, 5.0, 5.0], rtol=1e-6)
    np.testing.assert_array_equal(signal("td"), [1.0, 2.0, 0.5, 0.5])
    np.testing.assert_array_equal(signal("loss"), item_loss)
    np.testing.assert_array_equal(signal("uniform"), 1.0)


def test_categorical_projection_by_hand_with_three_atoms():
    support = jnp.array([0.0, 1.0, 2.0])
    atoms = jnp.array(
        [
            [0.5, 1.0, 2.5],  # 0.5 splits 50/50 on z0,z1; 1.0 on z1; 2.5 clips to z2
            [-3.0, 1.25, 1.75],  # clip to z0; 1.25 -> 0.75 z1 + 0.25 z2; 1.75 -> 0.25 z1 + 0.75 z2
        ]
    )
    probs = jnp.array([[0.2, 0.3, 0.5], [0.4, 0.4, 0.2]])
    projected = losses.categorical_projection(atoms, probs, support)
    expected = np.array(
        [
            [0.1, 0.1 + 0.3, 0.5],
            [0.4, 0.4 * 0.75 + 0.2 * 0.25, 0.4 * 0.25 + 0.2 * 0.75],
        ]
    )
    np.testing.assert_allclose(projected, expected, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(projected.sum(-1), 1.0, rtol=1e-6)


def test_categorical_projection_conserves_mass_and_mean_inside_support():
    rng = np.random.default_rng(1)
    support = jnp.linspace(-10.0, 10.0, 51)
    logits = rng.normal(size=(64, 51))
    probs = jnp.asarray(np.exp(logits) / np.exp(logits).sum(-1, keepdims=True), jnp.float32)
    r, gamma = jnp.asarray(rng.uniform(-1, 1, size=(64, 1)), jnp.float32), 0.9
    atoms = r + gamma * support[None, :]  # inside [-10, 10]: no clipping
    projected = np.asarray(losses.categorical_projection(atoms, probs, support))
    assert projected.min() >= 0.0
    np.testing.assert_allclose(projected.sum(-1), 1.0, rtol=1e-5)
    # The linear split preserves the mean when nothing is clipped.
    np.testing.assert_allclose(projected @ np.asarray(support), np.sum(np.asarray(atoms) * np.asarray(probs), -1), atol=1e-4)


def test_categorical_double_q_uses_online_argmax_and_cross_entropy():
    support = jnp.array([0.0, 1.0, 2.0])
    big = 30.0
    # Target net: action 0 is surely at z=0, action 1 surely at z=2 (greedy for the target).
    logits_t_target = jnp.array([[[big, 0.0, 0.0], [0.0, 0.0, big]]])
    q_t_online = jnp.array([[1.0, 0.0]])  # online prefers action 0 -> target mass at z=0
    logits_tm1 = jnp.array([[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]])
    r_t, discount_t = jnp.array([1.0]), jnp.array([0.5])
    result = losses.categorical_double_q(logits_tm1, jnp.array([1]), r_t, discount_t, logits_t_target, q_t_online, support)
    # Target atoms r + 0.5 z with all mass on z=0 -> atom 1.0 -> projected [0, 1, 0].
    log_p = np.log(np.exp([1.0, 2.0, 3.0]) / np.exp([1.0, 2.0, 3.0]).sum())
    np.testing.assert_allclose(result.loss, [-log_p[1]], rtol=1e-5)
    np.testing.assert_allclose(result.q_sa, [np.exp(log_p) @ np.array([0.0, 1.0, 2.0])], rtol=1e-5)
    np.testing.assert_allclose(result.target_q, [1.0], rtol=1e-5)

    # Terminal: the target collapses onto r (=1 -> z1) whatever the next state.
    terminal = losses.categorical_double_q(logits_tm1, jnp.array([0]), r_t, jnp.array([0.0]), logits_t_target, -q_t_online, support)
    np.testing.assert_allclose(terminal.loss, [np.log(3.0)], rtol=1e-5)
    np.testing.assert_allclose(terminal.target_q, [1.0], rtol=1e-6)

    # Only the online logits at s get gradients.
    grads = jax.grad(
        lambda lt, ln: losses.categorical_double_q(lt, jnp.array([1]), r_t, discount_t, ln, q_t_online, support).loss.sum(),
        argnums=(0, 1),
    )(logits_tm1, logits_t_target)
    np.testing.assert_array_equal(grads[1], 0.0)
    assert np.abs(np.asarray(grads[0][0, 1])).sum() > 0 and np.all(np.asarray(grads[0][0, 0]) == 0)
