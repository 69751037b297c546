"""Q-networks for DDDQN and Rainbow (paper sections 3, 4 and 5.2), in flax linen.

Input: observations `obs` of shape (B, H, W, 5), float32 in [-1, 1], channels
last (height, belief, entropy, position, rotation), H = W = 34 for the large
preset and 29 for the small one. Output: `QNetworkOutput` with
`q_values` (B, A) and, for the distributional (C51) head, `logits` (B, A, N).

Variable collections (what `QNetwork.init` returns):

* ``params``: all trainable weights (a plain pytree; vmap it over seeds).
* ``spectral``: only for ``torso="deep"``: the power-iteration vector ``u`` of
  the spectral-normalised dense layer. It is *state*, not a parameter. In the
  training step apply the online net once with ``update_spectral=True`` and
  ``mutable=["spectral"]`` and keep the returned collection; everywhere else
  (acting, the target net, the online net at s') pass
  ``update_spectral=False`` and nothing is mutable::

      variables = net.init(key, obs)                    # {"params", "spectral"?}
      out = net.apply(variables, obs)                   # greedy / eval
      out = net.apply(variables, obs, noise_key=k)      # noisy acting
      out, new_state = net.apply(variables, obs, noise_key=k,
                                 update_spectral=True, mutable=["spectral"])
      variables = {**variables, **new_state}            # carry `u` forward

Noise: noisy layers take an explicit ``noise_key`` (a jax.random key). With a
key they draw fresh factorised Gaussian noise (one sample shared by the whole
batch, as in Fortunato et al.); with ``noise_key=None`` they use their mean
weights only, so the output is deterministic.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from agents.views import (VIEWS, egocentric_view, grid_egocentric_view, local_cells, move_pose_windows, move_values,
                          move_windows, planar_moves, pose_values, square_offsets, value_channel, value_fields)

Array = jax.Array


class QNetworkOutput(NamedTuple):
    """What `QNetwork` returns.

    q_values: (B, A) float32, expected Q(s, a) (for C51: sum_j softmax(logits)_j z_j).
    logits:   (B, A, N) float32 logits over the N support atoms, or None for a
              non-distributional head.
    """

    q_values: Array
    logits: Array | None


# ---------------------------------------------------------------------------
# Layers
# ---------------------------------------------------------------------------


def _scaled_noise(key: Array, size: int) -> Array:
    """f(x) = sign(x) sqrt(|x|) of standard normal noise, shape (size,)."""
    x = jax.random.normal(key, (size,))
    return jnp.sign(x) * jnp.sqrt(jnp.abs(x))


class NoisyDense(nn.Module):
    """Dense layer with factorised Gaussian noise (Fortunato et al. 2018, eq. 10-11).

    y = x (mu_W + sigma_W * f(eps_in) f(eps_out)^T) + mu_b + sigma_b * f(eps_out).
    Init: mu ~ U[-1/sqrt(p), 1/sqrt(p)], sigma = sigma0 / sqrt(p), p = fan-in.

    Call with `x` (B, p) and `noise_key` (a jax.random key or None).
    None -> mean weights only (deterministic). Returns (B, features).
    """

    features: int
    sigma0: float = 0.5

    @nn.compact
    def __call__(self, x: Array, noise_key: Array | None = None) -> Array:
        fan_in = x.shape[-1]
        bound = 1.0 / fan_in**0.5
        # Explicit float32: a weak-typed parameter would make the first
        # optimiser step change the pytree's types and trigger a recompile.
        uniform = lambda key, shape: jax.random.uniform(key, shape, jnp.float32, -bound, bound)
        constant = lambda key, shape: jnp.full(shape, self.sigma0 * bound, jnp.float32)
        mu_w = self.param("mu_kernel", uniform, (fan_in, self.features))
        mu_b = self.param("mu_bias", uniform, (self.features,))
        sigma_w = self.param("sigma_kernel", constant, (fan_in, self.features))
        sigma_b = self.param("sigma_bias", constant, (self.features,))
        if noise_key is None:
            return x @ mu_w + mu_b
        key_in, key_out = jax.random.split(noise_key)
        eps_in = _scaled_noise(key_in, fan_in)
        eps_out = _scaled_noise(key_out, self.features)
        # x (mu_W + sigma_W * eps_in eps_out^T) without building the noise matrix.
        noisy_part = ((x * eps_in) @ sigma_w) * eps_out
        return x @ mu_w + noisy_part + mu_b + sigma_b * eps_out


def _l2_normalize(x: Array, eps: float = 1e-12) -> Array:
    return x / jnp.sqrt(jnp.sum(x * x) + eps)


class SpectralNormDense(nn.Module):
    """Dense layer whose kernel is divided by its largest singular value.

    sigma is estimated by power iteration (Miyato et al. 2018): one iteration
    per call, starting from the vector ``u`` (features,) kept in the
    ``spectral`` collection; `init` runs `init_power_iterations` so that
    sigma is already accurate at step 0 (within ~1% for a random 1600x512
    kernel, whose top singular values nearly coincide). Gradients flow
    through sigma but not through the power-iteration vectors
    (stop_gradient), as in the original.

    update_spectral=True writes the new ``u`` (requires mutable=["spectral"]).
    Input (B, p) -> output (B, features).
    """

    features: int
    init_power_iterations: int = 100

    @nn.compact
    def __call__(self, x: Array, update_spectral: bool = False) -> Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        initializing = self.is_initializing()
        u_var = self.variable(
            "spectral",
            "u",
            lambda: _l2_normalize(jax.random.normal(self.make_rng("params"), (self.features,))),
        )
        w = jax.lax.stop_gradient(kernel)

        def power_iteration(u: Array) -> tuple[Array, Array]:
            v = _l2_normalize(w @ u)  # (p,)
            return _l2_normalize(w.T @ v), v  # (features,), (p,)

        u = u_var.value
        if initializing:
            u = jax.lax.fori_loop(0, self.init_power_iterations, lambda _, u: power_iteration(u)[0], u)
        u, v = power_iteration(u)
        sigma = v @ kernel @ u  # differentiable in kernel; = |W u| at the fixed point
        if update_spectral or initializing:
            u_var.value = u
        return x @ (kernel / sigma) + bias


# ---------------------------------------------------------------------------
# Torsos: (B, H, W, C) -> (B, F) features
# ---------------------------------------------------------------------------


def _flatten_beside(x: Array, skip: Array | None) -> Array:
    """(B, H, W, C) conv features -> (B, H*W*C), with the (B, K) `skip` features appended when given."""
    x = x.reshape(x.shape[0], -1)
    return x if skip is None else jnp.concatenate([x, skip], axis=-1)


class ShallowTorso(nn.Module):
    """Atari / Nature-DQN torso of Figure 17, adapted to a 34x34 (or 29x29) input.

    conv 8x8 s4 x32 -> conv 4x4 s2 x64 -> conv 3x3 s1 x64 -> dense 512, ReLU.
    'SAME' padding, because with 'VALID' the 34x34 input would shrink to 7, 2
    and then nothing; spatial sizes are 34 -> 9 -> 5 -> 5 (29 -> 8 -> 4 -> 4),
    so the dense layer sees 5*5*64 = 1600 features.
    """

    @nn.compact
    def __call__(self, obs: Array, update_spectral: bool = False, skip: Array | None = None) -> Array:
        del update_spectral  # no spectral norm in this torso
        x = nn.relu(nn.Conv(32, (8, 8), strides=4, padding="SAME")(obs))
        x = nn.relu(nn.Conv(64, (4, 4), strides=2, padding="SAME")(x))
        x = nn.relu(nn.Conv(64, (3, 3), strides=1, padding="SAME")(x))
        return nn.relu(nn.Dense(512)(_flatten_beside(x, skip)))


class ResidualBlock(nn.Module):
    """x + conv3x3(relu(conv3x3(relu(x)))) (pre-activation ResNet block, no norm)."""

    channels: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        y = nn.Conv(self.channels, (3, 3), padding="SAME")(nn.relu(x))
        y = nn.Conv(self.channels, (3, 3), padding="SAME")(nn.relu(y))
        return x + y


class DeepTorso(nn.Module):
    """Deep 3x3 residual torso in the spirit of Figure 16, sized for a CPU.

    stem conv 3x3 stride 2 -> stage 1: residual block -> stages 2, 3: conv
    3x3 stride 2 (downsampling) + residual block -> ReLU, flatten, then the
    spectral-normalised dense layer (paper, 5.2: "the largest fully
    connected layer, the one after the last convolution"). All 7 convs are
    3x3, and there are 3 residual blocks (`ResidualBlock`, two convs each).
    Default sizes: 34x34x5 -> 17x17x16 -> 17x17x16 -> 9x9x32 -> 5x5x64 ->
    1600 -> 512 (29x29x5 -> 15 -> 8 -> 4: 1024 -> 512).

    Why a strided stem: with a stride-1 stem at 34x34 (or 32 channels at
    17x17) the net is 3.5-5x slower than `ShallowTorso` on one CPU core
    (small channel counts at high resolution run far below peak). The
    stride-2 3x3 stem still sees every input cell (overlapping windows), so
    pose channels are mixed with the maps in the first layer, as section 4
    asks. Measured: ~2x the shallow net's update time, ~1.7x its acting
    time (`python -m experiments.bench_train`).
    """

    stage_channels: Sequence[int] = (16, 32, 64)
    dense_features: int = 512

    @nn.compact
    def __call__(self, obs: Array, update_spectral: bool = False, skip: Array | None = None) -> Array:
        x = nn.Conv(self.stage_channels[0], (3, 3), strides=2, padding="SAME")(obs)
        for stage, channels in enumerate(self.stage_channels):
            if stage > 0:
                x = nn.Conv(channels, (3, 3), strides=2, padding="SAME")(nn.relu(x))
            x = ResidualBlock(channels)(x)
        x = _flatten_beside(nn.relu(x), skip)
        return nn.relu(SpectralNormDense(self.dense_features)(x, update_spectral))


# ---------------------------------------------------------------------------
# Heads
# ---------------------------------------------------------------------------


def dueling_combine(value: Array, advantages: Array) -> Array:
    """Q = V + A - mean_a A (Wang et al. 2016, eq. 9).

    value (B, 1, ...) or broadcastable, advantages (B, A, ...) -> (B, A, ...).
    For C51 this is applied to the logits per atom: value (B, 1, N),
    advantages (B, A, N).
    """
    return value + advantages - jnp.mean(advantages, axis=1, keepdims=True)


def categorical_support(num_atoms: int, v_min: float, v_max: float) -> Array:
    """The C51 support z_j, (num_atoms,) evenly spaced in [v_min, v_max]."""
    return jnp.linspace(v_min, v_max, num_atoms)


class MoveHead(nn.Module):
    """A per-move advantage term whose weights all moves share: each move is scored from what lies around
    the cell it leads to, in the context of the whole map.

    For move a, with its target cell t_a = agent + (dx_a, dy_a):
        cells_a  the view's fine channels within `window_radius` of t_a (`views.move_windows`),
        poses_a  the value map at the 3 x 3 poses around t_a (`views.move_pose_windows`),
        fields_a the value channel's distance-weighted means around t_a at `scales`, and which way
                 they rise (`views.value_fields`), and (dx_a, dy_a) itself;
        A_a = head(relu(W_context features + W_move [cells_a, poses_a, fields_a, dx_a, dy_a])),
    the two dense layers and the (noisy) output layer `head` being the same for every a.

    __call__(features (B, F), view (B, S, S, 10) (`egocentric_view` with the value channel),
             poses (B, (2R+1)^2) at square_offsets(R >= 2), moves (A, 2) NumPy, noise_key)
      -> (B, A, N) advantage logits (N = outputs per action)
    """

    outputs: int
    noisy: bool = True
    sigma0: float = 0.5
    hidden: int = 128
    window_radius: int = 2
    scales: tuple[float, ...] = (2.0, 4.0, 8.0, 16.0)
    pose_radius = 2  # the poses it reads: within one move of each target

    @nn.compact
    def __call__(self, features: Array, view: Array, poses: Array, moves, noise_key: Array | None = None) -> Array:
        batch, num_moves = features.shape[0], len(moves)
        directions = jnp.broadcast_to(jnp.asarray(moves, jnp.float32), (batch, num_moves, 2))
        per_move = jnp.concatenate([move_windows(view, moves, self.window_radius), move_pose_windows(poses, moves),
                                    value_fields(view, moves, self.scales), directions], axis=-1)
        hidden = nn.relu(nn.Dense(self.hidden, name="context")(features)[:, None]
                         + nn.Dense(self.hidden, use_bias=False, name="move")(per_move))
        hidden = hidden.reshape(batch * num_moves, self.hidden)
        if self.noisy:
            out = NoisyDense(self.outputs, self.sigma0, name="head")(hidden, noise_key)
        else:
            out = nn.Dense(self.outputs, name="head")(hidden)
        return out.reshape(batch, num_moves, self.outputs)


class QNetwork(nn.Module):
    """Q-network for DDDQN (distributional=False, noisy=False) and Rainbow.

    Architecture: view (`agents.views`) -> torso ("deep" = `DeepTorso`,
    "shallow" = `ShallowTorso`; `local_cells`, `move_values` and `pose_values`, when on,
    join its conv features at its dense layer) -> head. The head is one
    (noisy) dense layer per stream: with dueling=True a value stream (1 x N
    outputs) and an advantage stream (A x N outputs) combined by
    `dueling_combine`; N = num_atoms for C51, N = 1 otherwise. Only the head is noisy ("the last layer is modified to
    be a noisy layer", section 5.2). With move_head=True (view="egocentric_value") each move's advantage
    also gets a term from one small network whose weights all moves share (`MoveHead`), so that a rule such
    as "go where the reward is" is learnt once, not once per move.

    __call__(obs (B,H,W,C) float32, noise_key=None, update_spectral=False)
      -> QNetworkOutput(q_values (B, A), logits (B, A, N) or None)
    """

    num_actions: int
    torso: str = "deep"  # "deep" | "shallow"
    view: str = "global"  # "global" (the observation as it is) | "egocentric" (`egocentric_view`)
    #                       | "egocentric_value" (`egocentric_view` with the `value_channel`)
    #                       | "egocentric_grid" (`grid_egocentric_view`, the coverage gridworld)
    dueling: bool = True
    distributional: bool = True
    noisy: bool = True
    num_atoms: int = 51
    v_min: float = -10.0
    v_max: float = 10.0
    sigma0: float = 0.5
    env_params: Any = None  # mapping_jax EnvParams: only the value channel, move_values and pose_values read it
    local_radius: int | None = None  # egocentric views: `local_cells` beside the torso's conv features
    move_values: bool = False  # mapping env: `move_values` beside them too
    pose_radius: int | None = None  # mapping env: `pose_values` at every pose within this many moves, too
    move_head: bool = False  # view="egocentric_value": the shared per-move advantage term (`MoveHead`)

    @nn.compact
    def __call__(
        self,
        obs: Array,
        noise_key: Array | None = None,
        update_spectral: bool = False,
    ) -> QNetworkOutput:
        if self.view not in VIEWS:
            raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {self.view!r}")
        needs_value = self.view == "egocentric_value" or self.move_values or self.pose_radius is not None \
            or self.move_head
        if needs_value and self.env_params is None:
            raise ValueError("view='egocentric_value' (and move_values, pose_radius, move_head) needs the env's "
                             "parameters (QNetwork.env_params)")
        if self.move_head and self.view != "egocentric_value":
            raise ValueError(f"move_head needs view='egocentric_value', got view={self.view!r}")
        batch, raw = obs.shape[0], obs
        value = value_channel(obs, self.env_params) if needs_value else None
        if self.view == "egocentric":
            obs = egocentric_view(obs)
        elif self.view == "egocentric_value":
            obs = egocentric_view(obs, value)
        elif self.view == "egocentric_grid":
            obs = grid_egocentric_view(obs)
        skip = []  # features handed to the torso's dense layer directly
        if self.move_values:
            skip.append(move_values(raw, value, self.env_params))
        # the value map at the poses within `pose_radius` moves; the move head reads those within 2
        grid_radius = max(self.pose_radius or 0, MoveHead.pose_radius if self.move_head else 0)
        poses = pose_values(raw, value, self.env_params, square_offsets(grid_radius)) if grid_radius else None
        if self.pose_radius is not None:
            side, cut = 2 * grid_radius + 1, grid_radius - self.pose_radius
            skip.append(poses.reshape(batch, side, side)[:, cut: side - cut, cut: side - cut].reshape(batch, -1))
        if self.local_radius is not None:
            skip.append(local_cells(obs, self.local_radius))
        skip = jnp.concatenate(skip, axis=-1) if skip else None
        if self.torso == "deep":
            features = DeepTorso()(obs, update_spectral, skip)
        elif self.torso == "shallow":
            features = ShallowTorso()(obs, skip=skip)
        else:
            raise ValueError(f"torso must be 'deep' or 'shallow', got {self.torso!r}")

        outputs_per_action = self.num_atoms if self.distributional else 1
        value_key, advantage_key = (
            jax.random.split(noise_key) if (self.noisy and noise_key is not None) else (None, None)
        )

        def head_layer(size: int, key: Array | None, name: str) -> Array:
            if self.noisy:
                return NoisyDense(size, self.sigma0, name=name)(features, key)
            return nn.Dense(size, name=name)(features)

        advantages = head_layer(self.num_actions * outputs_per_action, advantage_key, "advantage")
        advantages = advantages.reshape(batch, self.num_actions, outputs_per_action)
        if self.move_head:
            move_key = None if advantage_key is None else jax.random.fold_in(advantage_key, 1)
            advantages = advantages + MoveHead(outputs_per_action, self.noisy, self.sigma0)(
                features, obs, poses, planar_moves(self.env_params), move_key)
        if self.dueling:
            value = head_layer(outputs_per_action, value_key, "value").reshape(batch, 1, outputs_per_action)
            out = dueling_combine(value, advantages)  # (B, A, N)
        else:
            out = advantages

        if not self.distributional:
            return QNetworkOutput(q_values=out[..., 0], logits=None)
        support = categorical_support(self.num_atoms, self.v_min, self.v_max)
        q_values = jnp.sum(jax.nn.softmax(out, axis=-1) * support, axis=-1)
        return QNetworkOutput(q_values=q_values, logits=out)


# ---------------------------------------------------------------------------
# From the config
# ---------------------------------------------------------------------------


def make_network(config, num_actions: int, env_params: Any = None) -> QNetwork:
    """The QNetwork of a `agents.config.NetworkConfig` for an env with `num_actions` actions
    (`env_params`: the mapping env's EnvParams, needed by view="egocentric_value")."""
    return QNetwork(
        num_actions=num_actions,
        torso=config.torso,
        view=config.view,
        dueling=config.dueling,
        distributional=config.rainbow,
        noisy=config.rainbow,
        num_atoms=config.num_atoms,
        v_min=config.v_min,
        v_max=config.v_max,
        sigma0=config.sigma0,
        env_params=env_params,
        local_radius=config.local_radius,
        move_values=config.move_values,
        pose_radius=config.pose_radius,
        move_head=config.move_head,
    )
