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
    plain_vars = plain.init(k2, small_obs)
    np.testing.assert_array_equal(
        plain.apply(plain_vars, small_obs, noise_key=k1).q_values, plain.apply(plain_vars, small_obs).q_values
    )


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
    v = expected_q.init(jax.random.PRNGKey(9), small_obs)
    out, inter = expected_q.apply(v, small_obs, capture_intermediates=True)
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
# Egocentric view
# ---------------------------------------------------------------------------


def _egocentric_numpy(obs: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
    """Literal reading of `egocentric_view` for one obs (and its extra (X, Y) map): loop over view cells."""
    size_x, size_y = obs.shape[0] - 2, obs.shape[1] - 2
    size = max(size_x, size_y) + max(size_x, size_y) % 2
    x, y = np.argwhere(obs[..., 3] > -1)[0] - 1
    outside = np.array([1.0, 0.0, -1.0, -1.0] if extra is None else [1.0, 0.0, -1.0, 0.0, -1.0])

    def cell(i: int, j: int) -> np.ndarray:
        if 0 <= i < size_x and 0 <= j < size_y:
            inside = obs[i + 1, j + 1, :3] if extra is None else np.append(obs[i + 1, j + 1, :3], extra[i, j])
            return np.append(inside, 1.0)
        return outside

    canvas = np.array([[cell(x + di, y + dj) for dj in range(-size, size)] for di in range(-size, size)])
    fine = canvas[size // 2: size // 2 + size, size // 2: size // 2 + size]
    coarse = canvas.reshape(size, 2, size, 2, len(outside)).mean(axis=(1, 3))
    return np.concatenate([fine, coarse], axis=-1)


@pytest.mark.parametrize("preset", ["large", "small"])
def test_egocentric_view_matches_numpy_and_centres_the_agent(preset):
    from agents.networks import agent_cell, egocentric_view
    from mapping_jax.env import reset
    from mapping_jax.types import EnvParams
    from tests.conftest import random_bank

    params = EnvParams.preset(preset)
    bank = random_bank(params, n=3)
    obs, state = jax.jit(jax.vmap(lambda k: reset(k, params, bank)))(jax.random.split(jax.random.PRNGKey(4), 5))
    views = np.asarray(jax.jit(egocentric_view)(obs))
    size = params.grid_shape[0] + params.grid_shape[0] % 2
    assert views.shape == (5, size, size, 8)
    for b in range(5):
        np.testing.assert_array_equal(agent_cell(obs[b]), state.position[b, :2])
        np.testing.assert_allclose(views[b], _egocentric_numpy(np.asarray(obs[b])), atol=1e-6)
        x, y = np.asarray(state.position[b, :2])
        np.testing.assert_allclose(views[b, size // 2, size // 2, :3], obs[b, x + 1, y + 1, :3], atol=1e-6)
    extra = jax.random.uniform(jax.random.PRNGKey(5), (5,) + params.grid_shape[:2])
    views = np.asarray(jax.jit(egocentric_view)(obs, extra))
    assert views.shape == (5, size, size, 10)
    for b in range(5):
        np.testing.assert_allclose(views[b], _egocentric_numpy(np.asarray(obs[b]), np.asarray(extra[b])), atol=1e-6)


def test_local_cells_are_the_map_cells_around_the_agent():
    """`local_cells` of an egocentric view: the obs's height, belief and entropy (and extra map) at the agent's
    cell + (di, dj), |di|, |dj| <= r, in that order, the outside values off the map (agents near a border too)."""
    from agents.networks import agent_cell, egocentric_view, local_cells
    from mapping_jax.env import reset
    from mapping_jax.types import EnvParams
    from tests.conftest import random_bank

    params, radius = EnvParams.large(), 7
    bank = random_bank(params, n=2)
    obs, _ = jax.jit(jax.vmap(lambda k: reset(k, params, bank)))(jax.random.split(jax.random.PRNGKey(6), 6))
    obs = np.array(obs)
    obs[:, :, :, 3] = -1.0
    cells = [(1, 2), (30, 31), (16, 16), (0, 0), (5, 27), (31, 0)]  # place the agent, some near a border
    for b, (x, y) in enumerate(cells):
        obs[b, x + 1, y + 1, 3] = 0.5
    extra = np.asarray(jax.random.uniform(jax.random.PRNGKey(7), (6, 32, 32)))
    got = np.asarray(jax.jit(local_cells, static_argnums=1)(egocentric_view(jnp.asarray(obs), jnp.asarray(extra)), radius))
    assert got.shape == (6, 15 * 15 * 5)
    for b, (x, y) in enumerate(cells):
        assert tuple(np.asarray(agent_cell(obs[b]))) == (x, y)
        expected = []
        for i in range(x - radius, x + radius + 1):
            for j in range(y - radius, y + radius + 1):
                if 0 <= i < 32 and 0 <= j < 32:
                    expected.append([*obs[b, i + 1, j + 1, :3], extra[b, i, j], 1.0])
                else:
                    expected.append([1.0, 0.0, -1.0, 0.0, -1.0])
        np.testing.assert_allclose(got[b], np.ravel(expected), atol=1e-6)


def test_local_cells_reach_the_dense_layer_and_off_is_the_plain_network():
    from agents.networks import make_network
    from agents.presets import get_config

    config = get_config("cpu_value", network=dict(local_radius=2))
    obs = jnp.zeros((2, 34, 34, 5)).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    local = make_network(config.network, 8, config.env.network_env_params())
    variables = local.init(jax.random.PRNGKey(1), obs)
    assert variables["params"]["ShallowTorso_0"]["Dense_0"]["kernel"].shape == (4 * 4 * 64 + 5 * 5 * 5, 512)
    plain = make_network(get_config("cpu_value").network, 8, config.env.network_env_params())
    conv = {k: v for k, v in variables["params"]["ShallowTorso_0"].items() if k.startswith("Conv")}
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), conv,
                                     {k: v for k, v in plain.init(jax.random.PRNGKey(1), obs)["params"]["ShallowTorso_0"].items()
                                      if k.startswith("Conv")}))
    # one cell beside the agent moves the local net's Q through the skip, even with every conv weight zeroed
    zeroed = jax.tree.map(jnp.zeros_like, variables)
    zeroed["params"]["ShallowTorso_0"]["Dense_0"] = variables["params"]["ShallowTorso_0"]["Dense_0"]
    zeroed["params"]["advantage"] = variables["params"]["advantage"]
    q = lambda o: local.apply(zeroed, o).q_values
    assert not np.allclose(q(obs), q(obs.at[:, 7, 7, 0].set(0.9)))


def test_egocentric_view_is_translation_equivariant():
    """The same surroundings at two absolute places give the same central view."""
    from agents.networks import egocentric_view
    from mapping_jax.observation import observe
    from mapping_jax.types import EnvParams, EnvState

    params = EnvParams.large()
    rng = np.random.default_rng(0)
    heights = np.full((32, 32), 5, np.int32)
    belief = np.zeros((32, 32), np.float32)
    patch_h, patch_b = rng.integers(3, 13, (5, 5)), rng.normal(0, 3, (5, 5)).astype(np.float32)
    obs = []
    for x, y in [(6, 9), (20, 17)]:
        h, b = heights.copy(), belief.copy()
        h[x - 2: x + 3, y - 2: y + 3], b[x - 2: x + 3, y - 2: y + 3] = patch_h, patch_b
        state = EnvState(heights=jnp.asarray(h), litter=jnp.zeros((32, 32), bool), belief=jnp.asarray(b),
                         labelled=jnp.zeros((32, 32), bool), discovered=jnp.zeros((32, 32), bool),
                         position=jnp.array([x, y, 14]), rotation=jnp.eye(3, dtype=jnp.int32),
                         step=jnp.int32(0), entropy_sum=jnp.float32(0), n_found=jnp.int32(0),
                         n_false=jnp.int32(0), n_labelled=jnp.int32(0), n_discovered=jnp.int32(0),
                         position_history=-jnp.ones((22, 3), jnp.int32), map_id=jnp.int32(0),
                         augmentation=jnp.int32(0))
        obs.append(observe(state, params))
    views = np.asarray(egocentric_view(jnp.stack(obs)))
    np.testing.assert_array_equal(views[0, 12:21, 12:21, :4], views[1, 12:21, 12:21, :4])
    assert not np.array_equal(views[0, ..., 4:], views[1, ..., 4:])  # the map border is elsewhere


def test_grid_egocentric_view_matches_numpy_and_puts_the_agent_at_the_centre():
    """A literal reading (loop over view cells) on random gridworld states; off the grid is a wall."""
    from agents.networks import grid_egocentric_view
    from mapping_jax import gridworld as gw

    params = gw.GridParams()
    bank = jnp.asarray(gw.random_layouts(jax.random.key(1), 3, shape=(5, 7)))
    obs, _ = jax.vmap(lambda k: gw.reset(k, params, bank))(jax.random.split(jax.random.key(2), 4))
    obs = obs.at[..., 1].multiply(jax.random.uniform(jax.random.key(3), obs.shape[:3]))  # entropy varies by cell
    views = np.asarray(jax.jit(grid_egocentric_view)(obs))
    assert views.shape == (4, 9, 13, 3)
    for b in range(4):
        o = np.asarray(obs[b])
        (x, y), = np.argwhere(o[..., 2] == 1.0)
        for i in range(9):
            for j in range(13):
                gx, gy = x + i - 4, y + j - 6
                inside = 0 <= gx < 5 and 0 <= gy < 7
                expected = (o[gx, gy, 0], o[gx, gy, 1], 1.0) if inside else (1.0, 0.0, 0.0)
                np.testing.assert_allclose(views[b, i, j], expected, atol=1e-6)
        assert views[b, 4, 6, 0] == 0.0 and views[b, 4, 6, 2] == 1.0  # the agent's own cell: free, on the grid


def test_value_channel_closed_form():
    """Two depth layers, beliefs on both sides of the L and D thresholds: the channel is the planner's
    remaining value q / l + [not in D] / h (q the posterior of the depth prior and the belief), scaled."""
    from agents.networks import value_channel
    from agents.planner import PlannerCarry, remaining_value
    from mapping_jax.litter import litter_prior
    from mapping_jax.observation import observe
    from mapping_jax.types import EnvParams, EnvState

    params = EnvParams.large()
    heights = np.full((32, 32), 9, np.int32)
    heights[:8] = 4  # a valley: the deepest layer
    logodds = np.zeros((32, 32), np.float32)
    logodds[0, :4] = [7.5, 9.5, -9.5, -2.0]  # labelled; labelled and discovered; discovered; neither
    state = EnvState(heights=jnp.asarray(heights), litter=jnp.zeros((32, 32), bool), belief=jnp.asarray(logodds),
                     labelled=jnp.asarray(logodds >= params.litter_logodds),
                     discovered=jnp.asarray(np.abs(logodds) >= params.discovered_logodds),
                     position=jnp.array([16, 16, 14]), rotation=jnp.eye(3, dtype=jnp.int32), step=jnp.int32(0),
                     entropy_sum=jnp.float32(0), n_found=jnp.int32(0), n_false=jnp.int32(0),
                     n_labelled=jnp.int32(0), n_discovered=jnp.int32(0),
                     position_history=-jnp.ones((22, 3), jnp.int32), map_id=jnp.int32(0), augmentation=jnp.int32(0))
    got = np.asarray(value_channel(observe(state, params)[None], params)[0])
    prior = np.clip(np.asarray(litter_prior(jnp.asarray(heights), params)), 1e-4, 1 - 1e-4)
    q = 1.0 / (1.0 + (1.0 - prior) / prior * np.exp(-logodds))
    expected = np.where(logodds >= params.litter_logodds, 0.0, q) / params.litter_divisor + np.where(
        np.abs(logodds) >= params.discovered_logodds, 0.0, 1.0) / params.entropy_divisor
    scale = 1.0 / params.litter_divisor + 1.0 / params.entropy_divisor
    np.testing.assert_allclose(got, expected / scale, rtol=1e-4, atol=1e-6)
    assert got[0, 1] == 0.0 and got[10, 10] < got[5, 10] <= 1.0  # paid out; the valley is worth more
    carry = PlannerCarry(prior_logodds=jnp.log(prior) - jnp.log1p(-prior), cells=None, log_ratio=None)
    planner = np.asarray(remaining_value(state, carry, params)).reshape(32, 32) / scale
    np.testing.assert_allclose(got, planner, rtol=1e-4, atol=1e-6)


def test_egocentric_network_runs_on_observations():
    net = QNetwork(num_actions=8, torso="shallow", view="egocentric", num_atoms=11)
    obs = _obs(jax.random.PRNGKey(0), 2).at[..., 3].set(-1.0).at[:, 5, 7, 3].set(0.2)
    variables = net.init(jax.random.PRNGKey(1), obs)
    assert variables["params"]["ShallowTorso_0"]["Conv_0"]["kernel"].shape == (8, 8, 8, 32)
    assert net.apply(variables, obs).q_values.shape == (2, 8)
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
    variables = net.init(jax.random.PRNGKey(1), obs)
    assert variables["params"]["ShallowTorso_0"]["Conv_0"]["kernel"].shape == (8, 8, 10, 32)
    q = jax.jit(lambda v, o: net.apply(v, o).q_values)(variables, obs)
    assert q.shape == (2, 8) and bool(jnp.all(jnp.isfinite(q)))
