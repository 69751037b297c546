"""TrainConfig presets, validation and `--set key=value` overrides."""

from __future__ import annotations

import math

import pytest

from agents.config import PRESETS, TrainConfig, apply_overrides, get_config
from experiments.train import build_parser, resolve_config


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_are_valid_and_round_trip_through_json(name):
    config = get_config(name)
    assert config.name == name
    assert TrainConfig.from_json(config.to_json()) == config
    assert config.env_params().n_actions in (4, 8)
    hash(config)  # frozen: usable as a static jit argument


def test_paper_presets_match_reference():
    small = get_config("dddqn_small")
    assert (small.algorithm, small.env_preset, small.reward_l, small.reward_h, small.lr) == ("dddqn", "small", 10.0, 100.0, 1e-7)
    assert small.env_params().max_steps == 800
    large = get_config("rainbow_large")
    assert (large.lr, large.total_env_steps, large.exploration_off_step, large.buffer_size) == (1e-6, 10_000_000, 5_000_000, 1_500_000)
    assert large.env_params().max_steps == 400 and large.env_params().collision_mode == "terminate"
    assert math.isinf(get_config("rainbow_large_no_entropy").reward_h)
    assert get_config("rainbow_large_h10").reward_h == 10.0
    assert get_config("rainbow_large_shallow").torso == "shallow"
    cf = get_config("rainbow_large_collision_free")
    assert cf.collision_free and cf.reward_h == 25.0 and cf.env_params().collision_mode == "forbid"
    # The paper's modified PER is rank-based (section 4); the cpu preset keeps the proportional one.
    assert all(get_config(name).per_scheme == "rank" for name in PRESETS if name.startswith(("rainbow_large", "dddqn")))
    with pytest.raises(ValueError, match="needs a non-uniform priority"):
        get_config("rainbow_large", priority="uniform")
    cpu = get_config("cpu")
    assert cpu.per_scheme == "proportional"
    assert cpu.collision_free and cpu.env_preset == "large" and cpu.buffer_size <= 200_000


def test_evaluation_env_follows_the_protocol():
    params = get_config("rainbow_large").eval_env_params()
    assert params.start == "centre" and params.collision_mode == "forbid"


def test_overrides_parse_types():
    config = apply_overrides(get_config("cpu"), ["lr=3e-4", "torso=deep", "collision_free=false",
                                                 "total_env_steps=2_000_000", "reward_h=inf", "num_envs=64"])
    assert config.lr == 3e-4 and config.torso == "deep" and config.collision_free is False
    assert config.total_env_steps == 2_000_000 and math.isinf(config.reward_h) and config.num_envs == 64


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("lr=-1e-4", "lr must be a positive"),
        ("batch_size=999999", "exceeds buffer_size"),
        ("torso=wide", "torso must be one of"),
        ("nonsense=1", "unknown config field"),
        ("num_envs=3.5", "expects an integer"),
        ("collision_free=maybe", "expects a boolean"),
        ("gamma=1.0", "gamma must be in"),
        ("lr", "expects key=value"),
        ("env_steps_per_update=7", "must divide one another"),
        ("per_scheme=sumtree", "per_scheme must be"),
        ("rank_every=0", "rank_every must be >= 1"),
    ],
)
def test_bad_values_raise_clear_errors(assignment, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(get_config("cpu"), [assignment])


def test_unknown_config_name():
    with pytest.raises(ValueError, match="unknown config 'nope'"):
        get_config("nope")
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        get_config("cpu", bogus=1)


def test_all_problems_reported_at_once():
    with pytest.raises(ValueError) as info:
        TrainConfig(lr=-1.0, n_step=0, gamma=2.0)
    text = str(info.value)
    assert "lr" in text and "n_step" in text and "gamma" in text


def test_cli_resolves_preset_steps_seed_and_sets(tmp_path):
    args = build_parser().parse_args(["--config", "tiny", "--out", str(tmp_path / "run"), "--steps", "8000",
                                      "--seed", "3", "--set", "lr=1e-4", "--set", "n_step=5"])
    config, resuming = resolve_config(args)
    assert not resuming
    assert (config.total_env_steps, config.seed, config.lr, config.n_step) == (8000, 3, 1e-4, 5)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--config", "unknown", "--out", "x"])
