"""Tests for agents.networks: noisy layers, dueling, C51 head, spectral norm, shapes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.networks import (
    NoisyDense,
    QNetwork,
    SpectralNormDense,
    categorical_support,
    dueling_combine,
)

LARGE_OBS = (34, 34, 5)
SMALL_OBS = (29, 29, 5)


def _obs(key: jax.Array, batch: int, shape=LARGE_OBS) -> jax.Array:
    return jax.random.uniform(key, (batch,) + shape, minval=-1.0, maxval=1.0)


@pytest.fixture(scope="module")
def rainbow_deep():
    """Deep dueling C51 noisy net on the large preset, initialised once."""
    net = QNetwork(num_actions=8, torso="deep", v_min=-5.0, v_max=15.0)
    obs = _obs(jax.random.PRNGKey(1), 3)
    variables = jax.jit(net.init)(jax.random.PRNGKey(0), obs)
    apply = jax.jit(net.apply, static_argnames=("update_spectral", "mutable", "capture_intermediates"))
    return net, variables, obs, apply


# ---------------------------------------------------------------------------
# Noisy layers
# ---------------------------------------------------------------------------


def test_noisy_dense_init_and_noise():
    layer = NoisyDense(7, sigma0=0.5)
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 16))
    params = layer.init(jax.random.PRNGKey(1), x)["params"]
    np.testing.assert_allclose(params["sigma_kernel"], 0.5 / 4.0)  # sigma0 / sqrt(16)
    np.testing.assert_allclose(params["sigma_bias"], 0.5 / 4.0)
    assert np.abs(params["mu_kernel"]).max() <= 0.25  # U[-1/sqrt(p), 1/sqrt(p)]

    apply = lambda key: layer.apply({"params": params}, x, key)
    mean_only = np.asarray(x @ params["mu_kernel"] + params["mu_bias"])
    np.testing.assert_allclose(apply(None), mean_only, rtol=1e-6)
    np.testing.assert_array_equal(apply(None), apply(None))

    k1, k2 = jax.random.PRNGKey(2), jax.random.PRNGKey(3)
    np.testing.assert_array_equal(apply(k1), apply(k1))
    assert np.abs(apply(k1) - apply(k2)).max() > 1e-2
    assert np.abs(apply(k1) - mean_only).max() > 1e-2

    # Factorised noise: y - mean = (x * f(e_in)) @ sigma_W * f(e_out) + sigma_b * f(e_out).
    # So with sigma = 0 the layer is exactly the mean layer for any key.
    zero_sigma = {**params, "sigma_kernel": jnp.zeros_like(params["sigma_kernel"]), "sigma_bias": jnp.zeros(7)}
    np.testing.assert_allclose(layer.apply({"params": zero_sigma}, x, k1), mean_only, rtol=1e-6)


def test_network_noise_key_controls_randomness(rainbow_deep):
    net, variables, obs, apply = rainbow_deep
    k1, k2 = jax.random.PRNGKey(5), jax.random.PRNGKey(6)
    q = lambda key: np.asarray(apply(variables, obs, noise_key=key).q_values)
    np.testing.assert_array_equal(q(None), q(None))
    np.testing.assert_array_equal(q(k1), q(k1))
    assert np.abs(q(k1) - q(k2)).max() > 1e-4
    assert np.abs(q(k1) - q(None)).max() > 1e-4

    plain = QNetwork(num_actions=4, torso="shallow", noisy=False, distributional=False)
    small_obs = _obs(k1, 2, SMALL_OBS)
    plain_vars = jax.jit(plain.init)(k2, small_obs)
    plain_q = jax.jit(lambda key: plain.apply(plain_vars, small_obs, noise_key=key).q_values)
    np.testing.assert_array_equal(plain_q(k1), plain_q(None))


# ---------------------------------------------------------------------------
# Dueling and C51 heads
# ---------------------------------------------------------------------------


def test_dueling_combine_matches_numpy():
    rng = np.random.default_rng(0)
    value, advantages = rng.normal(size=(5, 1, 3)), rng.normal(size=(5, 4, 3))
    expected = value + advantages - advantages.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(dueling_combine(jnp.asarray(value), jnp.asarray(advantages)), expected, atol=1e-6)


def test_dueling_network_output_minus_value_has_zero_mean(rainbow_deep):
    net, variables, obs, apply = rainbow_deep
    out, inter = apply(variables, obs, noise_key=jax.random.PRNGKey(7), capture_intermediates=True)
    value = inter["intermediates"]["value"]["__call__"][0].reshape(obs.shape[0], 1, -1)  # (B, 1, N)
    centred = np.asarray(out.logits - value)  # the advantage part, per atom
    np.testing.assert_allclose(centred.mean(axis=1), 0.0, atol=1e-5)
    assert np.abs(centred).max() > 1e-3  # advantages are not all zero

    expected_q = QNetwork(num_actions=4, torso="shallow", distributional=False, noisy=False)
    small_obs = _obs(jax.random.PRNGKey(8), 2, SMALL_OBS)
    v = jax.jit(expected_q.init)(jax.random.PRNGKey(9), small_obs)
    out, inter = jax.jit(lambda v, o: expected_q.apply(v, o, capture_intermediates=True))(v, small_obs)
    value = inter["intermediates"]["value"]["__call__"][0]  # (B, 1)
    assert out.logits is None and out.q_values.shape == (2, 4)
    np.testing.assert_allclose(np.mean(out.q_values - value, axis=1), 0.0, atol=1e-5)


def test_c51_head_is_a_distribution_with_matching_q(rainbow_deep):
    net, variables, obs, apply = rainbow_deep
    out = apply(variables, obs, noise_key=jax.random.PRNGKey(3))
    assert out.logits.shape == (3, 8, 51) and out.q_values.shape == (3, 8)
    assert np.all(np.isfinite(out.logits))
    logits = np.asarray(out.logits, np.float64)
    probs = np.exp(logits - logits.max(-1, keepdims=True))
    probs /= probs.sum(-1, keepdims=True)
    support = np.linspace(-5.0, 15.0, 51)
    np.testing.assert_allclose(categorical_support(51, -5.0, 15.0), support, atol=1e-6)
    np.testing.assert_allclose(out.q_values, (probs * support).sum(-1), rtol=1e-5, atol=1e-5)
    assert np.all(out.q_values >= -5.0) and np.all(out.q_values <= 15.0)


def test_shapes_for_both_presets_and_torsos():
    key = jax.random.PRNGKey(0)
    for torso in ("shallow", "deep"):
        for shape, actions in ((LARGE_OBS, 8), (SMALL_OBS, 4)):
            net = QNetwork(num_actions=actions, torso=torso, num_atoms=11)
            obs = _obs(key, 2, shape)
            out = jax.eval_shape(lambda o: net.init_with_output(key, o)[0], obs)
            assert out.q_values.shape == (2, actions)
            assert out.logits.shape == (2, actions, 11)
    with pytest.raises(ValueError):
        QNetwork(num_actions=4, torso="medium").init(key, _obs(key, 1))


def test_parameters_are_plain_float32_not_weak_typed(rainbow_deep):
    """Weak-typed params change type after one optimiser step and force a recompile."""
    _, variables, _, _ = rainbow_deep
    for leaf in jax.tree.leaves(variables):
        assert leaf.dtype == jnp.float32 and not leaf.weak_type
    assert set(variables) == {"params", "spectral"}


# ---------------------------------------------------------------------------
# Spectral norm
# ---------------------------------------------------------------------------


def test_spectral_norm_bounds_top_singular_value():
    rng = np.random.default_rng(0)
    # A 40x30 kernel with known singular values 7, 3, 1, ...
    left, _ = np.linalg.qr(rng.normal(size=(40, 40)))
    right, _ = np.linalg.qr(rng.normal(size=(30, 30)))
    singular = np.concatenate([[7.0, 3.0], np.linspace(1.0, 0.1, 28)])
    kernel = (left[:, :30] * singular) @ right.T

    layer = SpectralNormDense(30, init_power_iterations=1)
    x = jnp.asarray(rng.normal(size=(5, 40)), jnp.float32)
    variables = layer.init(jax.random.PRNGKey(0), x)
    variables = {"params": {**variables["params"], "kernel": jnp.asarray(kernel, jnp.float32)}, "spectral": variables["spectral"]}

    step = jax.jit(lambda v: layer.apply(v, x, update_spectral=True, mutable=["spectral"])[1])
    for _ in range(30):
        variables = {**variables, **step(variables)}
    u = np.asarray(variables["spectral"]["u"])
    sigma_estimate = np.linalg.norm(kernel @ u)
    np.testing.assert_allclose(sigma_estimate, 7.0, rtol=1e-3)
    y = layer.apply(variables, x)  # eval: no update, nothing mutable
    np.testing.assert_allclose(y, np.asarray(x) @ (kernel / 7.0), rtol=2e-3, atol=2e-4)
    assert np.linalg.svd(kernel / sigma_estimate, compute_uv=False)[0] == pytest.approx(1.0, rel=1e-3)

    # update_spectral=False leaves u untouched.
    _, state = layer.apply(variables, x, update_spectral=False, mutable=["spectral"])
    np.testing.assert_array_equal(state["spectral"]["u"], variables["spectral"]["u"])


def test_deep_net_spectral_layer_is_normalised_at_init(rainbow_deep):
    _, variables, _, _ = rainbow_deep
    kernel = np.asarray(variables["params"]["DeepTorso_0"]["SpectralNormDense_0"]["kernel"])
    u = np.asarray(variables["spectral"]["DeepTorso_0"]["SpectralNormDense_0"]["u"])
    top = np.sqrt(np.linalg.eigvalsh(kernel.T @ kernel)[-1])
    # Power iteration converges slowly on a random matrix (its top singular
    # values nearly coincide); `init_power_iterations` brings it within 1%.
    assert np.linalg.norm(kernel @ u) == pytest.approx(top, rel=1e-2)


# ---------------------------------------------------------------------------
# Views and their features in the network (the views themselves: tests/test_views.py)
# ---------------------------------------------------------------------------


def test_local_cells_reach_the_dense_layer_and_off_is_the_plain_network():
    from agents.networks import make_network
    from agents.presets import get_config

    config = get_config("cpu_value", network=dict(local_radius=2))
    obs = jnp.zeros((2, 34, 34, 5)).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    local = make_network(config.network, 8, config.env.network_env_params())
    variables = jax.jit(local.init)(jax.random.PRNGKey(1), obs)  # jitted: one compile, not one per op
    assert variables["params"]["ShallowTorso_0"]["Dense_0"]["kernel"].shape == (4 * 4 * 64 + 5 * 5 * 5, 512)
    plain = make_network(get_config("cpu_value").network, 8, config.env.network_env_params())
    convs = lambda params: {k: v for k, v in params["ShallowTorso_0"].items() if k.startswith("Conv")}
    plain_params = jax.jit(plain.init)(jax.random.PRNGKey(1), obs)["params"]
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), convs(variables["params"]),
                                     convs(plain_params)))
    # one cell beside the agent moves the local net's Q through the skip, even with every conv weight zeroed
    zeroed = jax.tree.map(jnp.zeros_like, variables)
    zeroed["params"]["ShallowTorso_0"]["Dense_0"] = variables["params"]["ShallowTorso_0"]["Dense_0"]
    zeroed["params"]["advantage"] = variables["params"]["advantage"]
    q = jax.jit(lambda o: local.apply(zeroed, o).q_values)
    assert not np.allclose(q(obs), q(obs.at[:, 7, 7, 0].set(0.9)))


def test_move_and_pose_values_reach_the_dense_layer_beside_the_local_cells():
    from agents.networks import QNetwork, make_network
    from agents.presets import get_config

    config = get_config("cpu_value", network=dict(local_radius=1, move_values=True, pose_radius=2))
    obs = jnp.zeros((2, 34, 34, 5)).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    net = make_network(config.network, 8, config.env.network_env_params())
    variables = jax.jit(net.init)(jax.random.PRNGKey(1), obs)  # jitted: the rays of 33 poses, compiled once
    features = 4 * 4 * 64 + 8 + 5 * 5 + 3 * 3 * 5  # conv, moves, poses, local cells
    assert variables["params"]["ShallowTorso_0"]["Dense_0"]["kernel"].shape == (features, 512)
    assert jax.jit(net.apply)(variables, obs).q_values.shape == (2, 8)
    with pytest.raises(ValueError, match="needs the env's parameters"):
        QNetwork(num_actions=8, torso="shallow", view="egocentric", move_values=True).init(jax.random.PRNGKey(1), obs)
    with pytest.raises(ValueError, match="needs the env's parameters"):
        QNetwork(num_actions=8, torso="shallow", view="egocentric", pose_radius=1).init(jax.random.PRNGKey(1), obs)


def test_egocentric_network_runs_on_observations():
    net = QNetwork(num_actions=8, torso="shallow", view="egocentric", num_atoms=11)
    obs = _obs(jax.random.PRNGKey(0), 2).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    variables = jax.jit(net.init)(jax.random.PRNGKey(1), obs)
    assert variables["params"]["ShallowTorso_0"]["Conv_0"]["kernel"].shape == (8, 8, 8, 32)
    assert jax.jit(lambda v, o: net.apply(v, o).q_values)(variables, obs).shape == (2, 8)
    with pytest.raises(ValueError, match="view must be one of"):
        QNetwork(num_actions=8, torso="shallow", view="polar").init(jax.random.PRNGKey(1), obs)
    with pytest.raises(ValueError, match="needs the env's parameters"):
        QNetwork(num_actions=8, torso="shallow", view="egocentric_value").init(jax.random.PRNGKey(1), obs)


def test_egocentric_value_network_sees_ten_channels():
    from agents.networks import make_network
    from agents.presets import get_config

    config = get_config("cpu_value")
    net = make_network(config.network, 8, config.env.network_env_params())
    obs = jnp.zeros((2, 34, 34, 5)).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    variables = jax.jit(net.init)(jax.random.PRNGKey(1), obs)
    assert variables["params"]["ShallowTorso_0"]["Conv_0"]["kernel"].shape == (8, 8, 10, 32)
    q = jax.jit(lambda v, o: net.apply(v, o).q_values)(variables, obs)
    assert q.shape == (2, 8) and bool(jnp.all(jnp.isfinite(q)))


def test_move_head_shares_its_weights_across_moves():
    """`MoveHead` scores every move with the same weights: permuting the moves permutes its advantages (the
    same noise too), and its parameters do not grow with the number of moves. In the QNetwork it sits beside
    the per-move dense advantage layer; it needs the egocentric value view."""
    from agents.networks import MoveHead, QNetwork, make_network
    from agents.presets import get_config
    from agents.views import egocentric_view, planar_moves, pose_values, square_offsets, value_channel
    from mapping_jax.types import EnvParams

    params = EnvParams.large(entropy_divisor=float("inf"))
    obs = _obs(jax.random.PRNGKey(0), 3).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    # jitted: run op by op, the views and the head compile each of their hundreds of small ops on their own
    def views(obs):
        value = value_channel(obs, params)
        return egocentric_view(obs, value), pose_values(obs, value, params, square_offsets(2))

    view, poses = jax.jit(views)(obs)
    features = jax.random.normal(jax.random.PRNGKey(2), (3, 512))
    moves = planar_moves(params)
    head = MoveHead(outputs=11)
    variables = jax.jit(lambda k: head.init(k, features, view, poses, moves))(jax.random.PRNGKey(1))
    four = jax.eval_shape(lambda k: head.init(k, features, view, poses, moves[:4]), jax.random.PRNGKey(1))
    assert jax.tree.map(jnp.shape, variables) == jax.tree.map(jnp.shape, four)
    perm = np.array([3, 0, 7, 5, 1, 6, 2, 4])
    for key in (None, jax.random.PRNGKey(9)):
        apply = lambda moves: jax.jit(lambda v: head.apply(v, features, view, poses, moves, key))(variables)
        out, permuted = apply(moves), apply(moves[perm])
        assert out.shape == (3, 8, 11) and np.ptp(np.asarray(out)) > 0
        np.testing.assert_allclose(permuted, out[:, perm], rtol=1e-5, atol=1e-6)

    config = get_config("cpu_no_entropy", network=dict(move_head=True))
    net = make_network(config.network, 8, config.env.network_env_params())
    full = jax.jit(net.init)(jax.random.PRNGKey(1), obs)
    assert set(full["params"]["MoveHead_0"]) == {"context", "move", "head"} and "advantage" in full["params"]
    q = jax.jit(lambda v, o, k: net.apply(v, o, noise_key=k).q_values)(full, obs, jax.random.PRNGKey(3))
    assert q.shape == (3, 8) and bool(jnp.all(jnp.isfinite(q)))
    with pytest.raises(ValueError, match="move_head needs view='egocentric_value', got view='egocentric'"):
        QNetwork(num_actions=8, torso="shallow", view="egocentric", move_head=True,
                 env_params=params).init(jax.random.PRNGKey(1), obs)
