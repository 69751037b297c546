"""TrainConfig parts, presets, validation (types included), old flat configs and `--set key=value`."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from agents.config import EnvConfig, NetworkConfig, OptimiserConfig, ReplayConfig, ScheduleConfig, TrainConfig
from agents.overrides import apply_overrides, parse_value
from agents.presets import PRESETS, get_config
from experiments.train import build_parser, resolve_config


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_are_valid_and_round_trip_through_json(name):
    config = get_config(name)
    assert config.name == name
    assert TrainConfig.from_json(config.to_json()) == config
    if config.env.kind == "mapping":
        assert config.env.params().n_actions in (4, 8)
    hash(config)  # frozen: usable as a static jit argument


def test_paper_presets_match_reference():
    small = get_config("dddqn_small")
    assert (small.network.algorithm, small.env.preset, small.env.litter_divisor, small.env.entropy_divisor, small.optimiser.lr) == (
        "dddqn", "small", 10.0, 100.0, 1e-7)
    assert small.env.params().max_steps == 800 and small.exploration.off_step is None
    large = get_config("rainbow_large")
    assert (large.optimiser.lr, large.schedule.total_env_steps, large.exploration.off_step, large.replay.buffer_size) == (
        1e-6, 10_000_000, 5_000_000, 1_500_000)
    assert large.env.params().max_steps == 400 and large.env.params().collision_mode == "terminate"
    assert math.isinf(get_config("rainbow_large_no_entropy").env.entropy_divisor)
    assert get_config("rainbow_large_h10").env.entropy_divisor == 10.0
    assert get_config("rainbow_large_shallow").network.torso == "shallow"
    cf = get_config("rainbow_large_collision_free")
    assert cf.env.collision_free and cf.env.entropy_divisor == 25.0 and cf.env.params().collision_mode == "forbid"
    # The paper's modified PER is rank-based (section 4); the cpu preset keeps the proportional one.
    assert all(get_config(n).replay.scheme == "rank" for n in PRESETS if n.startswith(("rainbow_large", "dddqn")))
    with pytest.raises(ValueError, match="needs a non-uniform priority"):
        get_config("rainbow_large", replay=dict(priority="uniform"))
    cpu = get_config("cpu")
    assert cpu.replay.scheme == "proportional" and cpu.env.collision_free and cpu.replay.buffer_size <= 200_000


def test_evaluation_env_follows_the_protocol():
    params = get_config("rainbow_large").env.eval_params()
    assert params.start == "centre" and params.collision_mode == "forbid" and params.max_steps == 400
    short = get_config("cpu", env=dict(max_steps=200, collision_free=False)).env  # training episodes only
    assert short.params().max_steps == 200 and short.params().collision_mode == "terminate"
    assert short.eval_params().max_steps == 400 and short.eval_params().collision_mode == "forbid"
    assert get_config("cpu", env=dict(preset="small", max_steps=300)).env.eval_params().max_steps == 800


def test_overrides_parse_types_by_part_and_bare_names():
    config = apply_overrides(get_config("cpu"), [
        "lr=3e-4", "network.torso=deep", "collision_free=false", "total_env_steps=2_000_000", "entropy_divisor=inf",
        "num_envs=64", "exploration.off_step=none", "max_grad_norm=off", "seed=3"])
    assert config.optimiser.lr == 3e-4 and config.network.torso == "deep" and config.env.collision_free is False
    assert config.schedule.total_env_steps == 2_000_000 and math.isinf(config.env.entropy_divisor)
    assert config.schedule.num_envs == 64 and config.exploration.off_step is None
    assert config.optimiser.max_grad_norm is None and config.seed == 3
    # Old flat names still work, 0 meaning "off" as before.
    old = apply_overrides(get_config("cpu"), ["per_scheme=rank", "priority_alpha=0.7", "exploration_off_step=0"])
    assert (old.replay.scheme, old.replay.alpha, old.exploration.off_step) == ("rank", 0.7, None)


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("lr=-1e-4", "lr must be a positive"),
        ("batch_size=999999", "exceeds buffer_size"),
        ("torso=wide", "torso must be one of"),
        ("nonsense=1", "unknown config field"),
        ("network.lr=1", "unknown config field"),
        ("num_envs=3.5", "expects an integer"),
        ("collision_free=maybe", "expects a boolean"),
        ("gamma=1.0", "gamma must be in"),
        ("lr", "expects key=value"),
        ("env_steps_per_update=7", "must divide one another"),
        ("scheme=sumtree", "scheme must be one of"),
        ("rank_every=0", "rank_every must be >= 1"),
        ("lr=nan", "lr must be finite"),
        ("off_step=0", "off_step must be >= 1"),
    ],
)
def test_bad_values_raise_clear_errors(assignment, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(get_config("cpu"), [assignment])


@pytest.mark.parametrize(
    "part, field, value, message",
    [
        (ScheduleConfig, "num_envs", 10.5, "num_envs must be an integer"),
        (ScheduleConfig, "num_envs", True, "num_envs must be an integer"),
        (EnvConfig, "collision_free", "yes", "collision_free must be a bool"),
        (EnvConfig, "collision_free", 1, "collision_free must be a bool"),
        (OptimiserConfig, "lr", math.inf, "lr must be finite"),
        (OptimiserConfig, "lr", "1e-3", "lr must be a number"),
        (ReplayConfig, "gamma", math.nan, "gamma must be finite"),
        (NetworkConfig, "torso", "wide", "torso must be one of"),
        (ScheduleConfig, "eval_every_env_steps", 1.5, "eval_every_env_steps must be an integer"),
    ],
)
def test_every_field_is_type_checked_when_given_programmatically(part, field, value, message):
    with pytest.raises(ValueError, match=message):
        part(**{field: value})


def test_each_agent_centred_view_needs_its_env():
    for view in ("egocentric", "egocentric_value"):
        with pytest.raises(ValueError, match=f"view='{view}' needs the mapping env, got kind='coverage'"):
            get_config("coverage", network=dict(view=view))
    with pytest.raises(ValueError, match="view='egocentric_grid' needs the coverage env, got kind='mapping'"):
        get_config("cpu", network=dict(view="egocentric_grid"))
    assert get_config("cpu_value").env.network_env_params() == get_config("cpu_value").env.params()
    assert get_config("coverage").env.network_env_params() is None
    for view in ("global", "egocentric_grid"):  # the local cells are read from the mapping env's egocentric view
        with pytest.raises(ValueError, match=f"local_radius must be >= 1 .* on an egocentric mapping view, got 3 with view='{view}'"):
            NetworkConfig(view=view, local_radius=3)
    with pytest.raises(ValueError, match="local_radius must be >= 1"):
        NetworkConfig(view="egocentric", local_radius=0)
    assert NetworkConfig(view="egocentric_value", local_radius=3).local_radius == 3
    with pytest.raises(ValueError, match="move_values needs an egocentric mapping view, got view='global'"):
        NetworkConfig(move_values=True)
    assert NetworkConfig(view="egocentric", move_values=True).move_values
    with pytest.raises(ValueError, match="pose_radius must be >= 1 .* got 0 with view='egocentric'"):
        NetworkConfig(view="egocentric", pose_radius=0)
    with pytest.raises(ValueError, match="pose_radius must be >= 1 .* got 2 with view='global'"):
        NetworkConfig(pose_radius=2)
    with pytest.raises(ValueError, match="move_head needs view='egocentric_value', got view='egocentric'"):
        NetworkConfig(view="egocentric", move_head=True)
    for part, field in (("network", "mirror_acting"), ("replay", "mirror"), ("exploration", "mirrored")):
        with pytest.raises(ValueError, match="mirror_acting, replay.mirror and exploration.mirrored need the mapping "
                                             "env's mirrors, got kind='coverage'"):
            get_config("coverage", **{part: {field: True}})
        assert getattr(getattr(get_config("cpu", **{part: {field: True}}), part), field)


def test_inf_only_where_it_means_something_and_ints_become_floats():
    assert math.isinf(EnvConfig(entropy_divisor=math.inf).entropy_divisor)
    with pytest.raises(ValueError, match="litter_divisor must be finite"):
        EnvConfig(litter_divisor=math.inf)
    lr = OptimiserConfig(lr=1).lr
    assert lr == 1.0 and isinstance(lr, float)


def test_all_problems_reported_at_once():
    with pytest.raises(ValueError) as info:
        ReplayConfig(batch_size=2.5, n_step=0, gamma=2.0)
    assert "batch_size" in str(info.value)  # type problems first
    with pytest.raises(ValueError) as info:
        ReplayConfig(n_step=0, gamma=2.0, q_floor=-1.0)
    assert all(name in str(info.value) for name in ("n_step", "gamma", "q_floor"))
    with pytest.raises(ValueError) as info:
        TrainConfig.from_dict({"optimiser": {"lr": -1.0, "policy_ema": 1.0}, "replay": {"n_step": 0},
                               "schedule": {"bogus": 1}, "env": {"layout": "tunel"}})
    text = str(info.value)
    assert "lr" in text and "n_step" in text and "bogus" in text and "policy_ema must be in (0, 1)" in text
    assert "layout must be 'random', one of open, pillars" in text and "got 'tunel'" in text


def test_old_flat_config_json_still_loads():
    """A config.json written before the parts existed: flat fields, 0 meaning off."""
    flat = dict(name="cpu", seed=1, env_preset="large", reward_l=1.0, reward_h=25.0, max_steps=0, collision_free=True,
                algorithm="rainbow", torso="shallow", lr=2.5e-4, max_grad_norm=10.0, huber_delta=0.0, gamma=0.97,
                n_step=3, batch_size=64, buffer_size=160_000, per_scheme="proportional", priority_alpha=0.5,
                num_envs=32, total_env_steps=960_000, learning_starts=10_000, env_steps_per_update=16,
                exploration="entropy", theta0=0.0, theta_final=0.02, theta_decay_steps=480_000,
                exploration_off_step=768_000, noisy_acting_off_with_exploration=True, eval_every_env_steps=100_000,
                checkpoint_every_chunks=10, v_min=-5.0, v_max=35.0, target_update_period=1000)
    config = TrainConfig.from_json(json.dumps(flat))
    assert config == dataclasses.replace(get_config("cpu"), seed=1)
    with pytest.raises(ValueError, match="unknown TrainConfig field.*wobble"):
        TrainConfig.from_dict({**flat, "wobble": 1})


def test_grouped_config_with_the_old_reward_names_still_loads():
    """Configs saved before reward_l / reward_h became litter_divisor / entropy_divisor."""
    saved = get_config("cpu_value").to_dict()
    env = saved["env"]
    env["reward_l"], env["reward_h"] = env.pop("litter_divisor"), env.pop("entropy_divisor")
    assert TrainConfig.from_json(json.dumps(saved)) == get_config("cpu_value")
    assert apply_overrides(get_config("cpu"), ["reward_h=10"]).env.entropy_divisor == 10.0  # old --set name


def test_parse_value_by_annotation():
    assert parse_value("x", tuple[int, int, int], "(16, 16, 24)") == (16, 16, 24)
    assert parse_value("x", int, "1e6") == 1_000_000
    with pytest.raises(ValueError, match="x expects a tuple"):
        parse_value("x", tuple[int, ...], "(1,")


def test_unknown_config_name():
    with pytest.raises(ValueError, match="unknown config 'nope'"):
        get_config("nope")
    with pytest.raises(ValueError, match="unknown TrainConfig part"):
        get_config("cpu", bogus=dict(x=1))
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        get_config("cpu", replay=dict(bogus=1))


def test_cli_resolves_preset_steps_seed_and_sets(tmp_path):
    args = build_parser().parse_args(["--config", "tiny", "--out", str(tmp_path / "run"), "--steps", "8000",
                                      "--seed", "3", "--set", "lr=1e-4", "--set", "replay.n_step=5"])
    config, resuming = resolve_config(args)
    assert not resuming
    assert (config.schedule.total_env_steps, config.seed, config.optimiser.lr, config.replay.n_step) == (8000, 3, 1e-4, 5)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--config", "unknown", "--out", "x"])


def test_cpu_move_presets_are_cpu_value_with_move_values():
    """The study compares cpu_move(_2h) with cpu_value(_2h) as one change: nothing else may differ."""
    for move, value in (("cpu_move", "cpu_value"), ("cpu_move_2h", "cpu_value_2h")):
        a, b = get_config(move), get_config(value)
        assert a.network.move_values and not b.network.move_values
        assert dataclasses.replace(a, name=b.name, network=dataclasses.replace(a.network, move_values=False)) == b


@pytest.mark.parametrize("name, variant", [("cpu_pose", "move_pose2"), ("cpu_stack", "pose_stack"),
                                           ("cpu_gamma90", "stack_gamma90"), ("cpu_no_entropy", "g90_no_entropy"),
                                           ("cpu_move_head", "ne_move_head_ema"),
                                           ("cpu_short_episodes", "mh_ep200"), ("cpu_deep", "mh_deep"),
                                           ("cpu_deep_short", "mh_deep_ep200")])
def test_study_finalist_presets_are_their_study_variants(name, variant):
    """`experiments.train --config NAME` trains the study's VARIANT runs: the same config but for its name."""
    from experiments.study import VARIANTS

    preset, sets = VARIANTS[variant]
    assert dataclasses.replace(apply_overrides(get_config(preset), sets), name=name) == get_config(name)


def test_cpu_mirror_trains_the_study_variant_and_acts_mirrored():
    """`--config cpu_mirror` trains mh_deep_mirror's runs; it differs in what training never reads, the acting."""
    from experiments.study import VARIANTS

    preset, sets = VARIANTS["mh_deep_mirror"]
    config = get_config("cpu_mirror")
    assert config.network.mirror_acting and config.replay.mirror
    trained = dataclasses.replace(config, name=preset, network=dataclasses.replace(config.network, mirror_acting=False))
    assert trained == dataclasses.replace(apply_overrides(get_config(preset), sets), name=preset)


def test_cpu_stack_is_cpu_pose_with_gamma_095_and_150_generated_maps():
    pose, stack = get_config("cpu_pose"), get_config("cpu_stack")
    assert pose.network.pose_radius == 2 and pose.network.move_values and stack.network == pose.network
    assert (stack.replay.gamma, stack.env.generated_maps, pose.replay.gamma, pose.env.generated_maps) == (0.95, 150, 0.97, 0)
