"""TD targets, losses and priorities for DDDQN and Rainbow (paper eq. 20, 23, 31).

rlax-style: pure functions over a batch, shapes in the docstrings. B = batch,
A = actions, N = atoms. Every target is wrapped in `stop_gradient`, so the
functions can be differentiated directly w.r.t. the online network's outputs.

`discount` is always the *bootstrap* discount of the (n-step) transition,
i.e. gamma^k, or 0 if the episode terminated within the k steps (see
`agents.replay`, n-step targets); truncation by a time limit is not a
termination and keeps gamma^k.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


def _select(values: Array, actions: Array) -> Array:
    """values (B, A, ...) indexed by actions (B,) int -> (B, ...)."""
    return jnp.take_along_axis(values, actions.reshape((-1, 1) + (1,) * (values.ndim - 2)), axis=1)[:, 0]


# ---------------------------------------------------------------------------
# Expected-value (DDDQN) losses
# ---------------------------------------------------------------------------


def double_q_td_error(
    q_tm1: Array,
    a_tm1: Array,
    r_t: Array,
    discount_t: Array,
    q_t_online: Array,
    q_t_target: Array,
) -> tuple[Array, Array]:
    """Double-Q TD error: the online net picks a* at s', the target net scores it.

    target = r_t + discount_t * q_t_target[a*],  a* = argmax_a q_t_online[a]
    td     = target - q_tm1[a_tm1]

    Args:
      q_tm1: (B, A) online Q(s, .).
      a_tm1: (B,) int actions taken in s.
      r_t: (B,) (n-step) returns.
      discount_t: (B,) bootstrap discounts gamma^k (0 if terminal).
      q_t_online: (B, A) online Q(s', .) (for action selection only).
      q_t_target: (B, A) target-net Q(s', .).
    Returns:
      (td_error (B,), target (B,)); target carries no gradient.
    """
    best_next = jnp.argmax(q_t_online, axis=-1)
    target = r_t + discount_t * _select(q_t_target, best_next)
    target = jax.lax.stop_gradient(target)
    return target - _select(q_tm1, a_tm1), target


def weighted_td_loss(td_error: Array, weights: Array, huber_delta: float | None = None) -> Array:
    """Importance-weighted loss of eq. 23: l = (1/|B|) sum_i w_i delta_i^2.

    With `huber_delta` = kappa, delta^2 is replaced by the usual DQN Huber
    loss 0.5 delta^2 if |delta| <= kappa else kappa (|delta| - kappa/2)
    (note the 0.5: its gradient is delta clipped to [-kappa, kappa]).

    td_error (B,), weights (B,) -> scalar.
    """
    if huber_delta is None:
        per_item = jnp.square(td_error)
    else:
        abs_td = jnp.abs(td_error)
        quadratic = jnp.minimum(abs_td, huber_delta)
        per_item = 0.5 * quadratic**2 + huber_delta * (abs_td - quadratic)
    return jnp.mean(jax.lax.stop_gradient(weights) * per_item)


def priority_signal(priority: str, td_error: Array, q_sa: Array, item_loss: Array, q_floor: float) -> Array:
    """(B,) raw PER priority signal >= 0 of each item, no gradient.

    "q_normalised" (eq. 31): |delta_N| = |delta| / max(|Q(s, a)|, q_floor), the
    modified PER's signal; the floor (reward units) avoids blowing up when
    Q ~ 0 (start of training, end of an episode). "td": |delta|. "loss": the
    per-item loss (the C51 cross-entropy). "uniform": ones.
    td_error, q_sa, item_loss (B,) -> (B,).
    """
    if priority == "q_normalised":
        signal = jnp.abs(td_error) / jnp.maximum(jnp.abs(q_sa), q_floor)
    elif priority == "td":
        signal = jnp.abs(td_error)
    elif priority == "loss":
        signal = item_loss
    else:
        signal = jnp.ones_like(td_error)
    return jax.lax.stop_gradient(signal)


# ---------------------------------------------------------------------------
# Distributional (C51) losses
# ---------------------------------------------------------------------------


def categorical_projection(target_atoms: Array, target_probs: Array, support: Array) -> Array:
    """Project a distribution on arbitrary atoms onto the fixed support (C51, Alg. 1).

    Each target atom z'_k (clipped to [z_0, z_{N-1}]) splits its mass between
    its two neighbours on the support, linearly in the distance:
    m_j = sum_k p_k * max(0, 1 - |clip(z'_k) - z_j| / dz).
    Mass is conserved whenever sum_k p_k = 1.

    Args:
      target_atoms: (B, K) atom locations, e.g. r + gamma^n z.
      target_probs: (B, K) their probabilities.
      support: (N,) evenly spaced z_j.
    Returns:
      (B, N) projected probabilities.
    """
    delta_z = support[1] - support[0]
    clipped = jnp.clip(target_atoms, support[0], support[-1])  # (B, K)
    # (B, K, N): weight of target atom k on support atom j.
    weight = jnp.clip(1.0 - jnp.abs(clipped[:, :, None] - support[None, None, :]) / delta_z, 0.0, 1.0)
    return jnp.sum(weight * target_probs[:, :, None], axis=1)


class CategoricalTDResult(NamedTuple):
    """Per-item outputs of `categorical_double_q`, all (B,).

    loss: cross-entropy between projected target and online distribution
          (the Rainbow loss and its usual priority).
    q_sa: expected online value Q(s, a) = sum_j p_j(s, a) z_j.
    target_q: expected (unprojected) target r + discount * sum_j p'_j z_j,
          so `target_q - q_sa` is the TD error of expected values, usable in
          eq. 31 via `q_normalised_td_error`.
    """

    loss: Array
    q_sa: Array
    target_q: Array


def categorical_double_q(
    logits_tm1: Array,
    a_tm1: Array,
    r_t: Array,
    discount_t: Array,
    logits_t_target: Array,
    q_t_online: Array,
    support: Array,
) -> CategoricalTDResult:
    """C51 loss with double-Q action selection (Rainbow).

    a* = argmax_a q_t_online(s', a) (online net); the target distribution is
    the target net's p'(s', a*) moved to r + discount * z and projected onto
    the support; loss = -sum_j m_j log softmax(logits_tm1[a_tm1])_j.

    Args:
      logits_tm1: (B, A, N) online logits at s.
      a_tm1: (B,) int actions.
      r_t: (B,) (n-step) returns.
      discount_t: (B,) bootstrap discounts gamma^k (0 if terminal).
      logits_t_target: (B, A, N) target-net logits at s'.
      q_t_online: (B, A) online expected Q at s' (action selection).
      support: (N,) atoms z_j.
    Returns:
      CategoricalTDResult of (B,) arrays.
    """
    best_next = jnp.argmax(q_t_online, axis=-1)
    target_probs = jax.nn.softmax(_select(logits_t_target, best_next), axis=-1)  # (B, N)
    target_atoms = r_t[:, None] + discount_t[:, None] * support[None, :]  # (B, N)
    projected = jax.lax.stop_gradient(categorical_projection(target_atoms, target_probs, support))
    log_probs = jax.nn.log_softmax(_select(logits_tm1, a_tm1), axis=-1)  # (B, N)
    loss = -jnp.sum(projected * log_probs, axis=-1)
    q_sa = jnp.sum(jnp.exp(log_probs) * support, axis=-1)
    target_q = jax.lax.stop_gradient(r_t + discount_t * jnp.sum(target_probs * support, axis=-1))
    return CategoricalTDResult(loss=loss, q_sa=q_sa, target_q=target_q)


# ---------------------------------------------------------------------------
# The learner's loss on a replay batch
# ---------------------------------------------------------------------------


def q_learning_loss(out, next_online_q: Array, next_target, batch, support: Array, rainbow: bool,
                    huber_delta: float | None) -> tuple[Array, tuple[Array, Array, Array]]:
    """The IS-weighted double-Q loss of a minibatch: C51 (Rainbow) or eq. 23 (DDDQN).

    Args:
      out: online `QNetworkOutput` at s (q_values (B, A), logits (B, A, N) or None).
      next_online_q: (B, A) online Q at s' (action selection).
      next_target: target-net `QNetworkOutput` at s'.
      batch: `agents.replay.Batch` (action, ret, discount, weight (B,)).
      support: (N,) C51 atoms (unused for DDDQN).
    Returns:
      (loss, (q_sa, td_error, item_loss)), all (B,) and free of gradients
      but the loss: the sum of w_i * item loss over the batch / B.
    """
    batch_size = batch.action.shape[0]
    if rainbow:
        res = categorical_double_q(out.logits, batch.action, batch.ret, batch.discount,
                                   next_target.logits, next_online_q, support)
        loss = jnp.sum(batch.weight * res.loss) / batch_size
        q_sa, td, item_loss = res.q_sa, res.target_q - res.q_sa, res.loss
    else:
        td, _ = double_q_td_error(out.q_values, batch.action, batch.ret, batch.discount,
                                  next_online_q, next_target.q_values)
        loss = weighted_td_loss(td, batch.weight, huber_delta)
        q_sa = _select(out.q_values, batch.action)
        item_loss = jnp.square(td)
    stop = jax.lax.stop_gradient
    return loss, (stop(q_sa), stop(td), stop(item_loss))
