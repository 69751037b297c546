"""The learning study: variants of the learner, several seeds each, one table.

    python -m experiments.study --out runs/study --variants global egocentric --seeds 0 1
    python -m experiments.study --out runs/study --variants global egocentric --seeds 0 1 --report  # the table only

A variant (`VARIANTS`) is a preset with a few `--set` overrides: the first
study's are the `cpu` preset on one 600k-env-step schedule (`SCHEDULE`);
the finalists are presets on their own full schedule,

    python -m experiments.study --out runs/final --variants cpu_value --seeds 0 1 2 --jobs 3

and the later ones change one thing in the finalist `cpu_value` (same
schedule, so its seeds are the control).

Each (variant, seed) is one `experiments.train` run in
`OUT/<variant>_s<seed>`: finished runs are skipped, interrupted ones resume
bit for bit (`--resume`). `--jobs 2` trains two runs at a time.

The report evaluates each run's final policy with the README protocol (the
40 held-out maps, centre start, collisions forbidden, oscillation breaker),
caches the curve in `<run>/study_eval.json`, and writes `OUT/study.md`: per
variant the litter found after 25 / 50 / 100 / 200 / 350 / 400 steps as mean
+- std over seeds, with the env steps, updates and training minutes reached
(from `metrics.jsonl`, so variants of different speed can be compared at
equal wall-clock too), then the lawn mower, greedy information gain and the
planner at horizons 2, 3 and 4 on the same maps, litter and noise
(`OUT/baselines.json`, evaluated once: about 33 CPU-minutes and 10 GB of
memory, most of it the horizon-4 planner's 4,096 paths per step); where each variant's mean curve is behind each
baseline's, every step from 25 to 400 (the issue's criterion), and where that gap is more than two standard errors
of the per-map gap (each run's curve on each of the 40 maps is cached as `per_map`; baselines read theirs from
`baselines.json` or from the curves_<agent>.csv beside a `--planners` record, where they have one); and
`OUT/study.png`: every variant's mean curve with its min-max band over seeds,
and the baselines' mean curves; the curves behind the plot (litter found at
steps 0..400, one list per seed) in `OUT/study_curves.json`.

`--ppo RUN ...` adds PPO runs of `experiments.train_ppo` (their own
evaluation with the same protocol, `RUN/eval/metrics.json`) to the table and
the plot: one row per network and PPO policy, mean +- std over the runs given.
`--mirror` adds a row "<variant>+mirror" per variant: the same runs acting on
Q averaged over the map's four mirrors (`agents.symmetry`, cached in
`<run>/study_eval_mirror.json`), a test-time ensemble that needs no training.
`--earlier CURVES` adds the learners of an earlier report's
`study_curves.json` (rows "(earlier report)"), so a round is compared with
the last one's finalists after their run directories are gone.
`--planners METRICS ...` adds the agents of `experiments.evaluate` records
(`metrics.json`, the README protocol) as further baselines, named by their
`--set` overrides, e.g. the planners given the learner's litter-only reward:
"planner:4 (entropy_divisor=inf)". A record without overrides stands in for
the built-in baselines of the same names, which are then neither evaluated
nor read from `baselines.json` (e.g. `results/planner_default/metrics.json`,
all five with their per-map curves).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from agents.runner import exit_if_failed, finished, run_command, run_dir, train_all
from mapping_jax.cli import exit_with_error

STEPS = (25, 50, 100, 200, 350, 400)

# The first study's budget: 600k env steps with the cpu preset's schedule scaled to it.
SCHEDULE = ("total_env_steps=600000", "theta_decay_steps=300000", "exploration_off_step=480000",
            "eval_every_env_steps=100000")


class Variant(NamedTuple):
    preset: str  # the `experiments.train --config` preset
    sets: tuple[str, ...] = ()  # its `--set` overrides


VARIANTS: dict[str, Variant] = {
    # The first study: the cpu preset on the 600k schedule.
    "global": Variant("cpu", SCHEDULE),  # the cpu preset as it is
    "egocentric": Variant("cpu", (*SCHEDULE, "view=egocentric")),
    "ego_stagger": Variant("cpu", (*SCHEDULE, "view=egocentric", "stagger_starts=true")),
    "ego_value": Variant("cpu", (*SCHEDULE, "view=egocentric_value", "stagger_starts=true")),  # plus the value channel
    # Finalists: presets on their own (full) schedule.
    "cpu_value": Variant("cpu_value"),
    "cpu_value_2h": Variant("cpu_value_2h"),
    "cpu_move_2h": Variant("cpu_move_2h"),
    # cpu_value with one change, on its schedule (720k env steps, so the 3 cpu_value seeds are the control).
    "value_h100": Variant("cpu_value", ("entropy_divisor=100",)),  # less entropy reward (the paper's h = 100)
    "value_gamma99": Variant("cpu_value", ("gamma=0.99",)),  # a longer horizon
    "value_gamma95": Variant("cpu_value", ("gamma=0.95",)),  # a shorter one (the planner discounts by 0.9)
    "value_gan150": Variant("cpu_value", ("generated_maps=150",)),  # 67 real + 150 GAN training maps (the paper: 220)
    "value_centre": Variant("cpu_value", ("train_start=centre",)),  # every training episode starts where evaluation does
    "value_lr_decay": Variant("cpu_value", ("lr_final=2.5e-5",)),  # lr cosine-decayed to a tenth over the run
    "value_n5": Variant("cpu_value", ("n_step=5",)),  # 5-step returns: the first moves' targets see more real reward
    "value_local7": Variant("cpu_value", ("local_radius=7",)),  # the 15 x 15 cells around the agent, raw, into the dense layer
    "value_move": Variant("cpu_value", ("move_values=true",)),  # each move's sensing rate (the planner's value map)
    # cpu_move with one change, on its schedule (the 3 value_move seeds above are the control).
    "move_atoms101": Variant("cpu_move", ("num_atoms=101",)),  # a C51 support twice as fine (0.4 per atom)
    "move_pose2": Variant("cpu_move", ("pose_radius=2",)),  # the value map at the 25 poses within 2 moves, too
    "move_pose3": Variant("cpu_move", ("pose_radius=3",)),  # ... at the 49 within 3 (the horizon-3 planner's reach)
    # cpu_pose with the two other changes that were ahead of their control after 50 steps (value_gamma95, value_gan150).
    "pose_stack": Variant("cpu_pose", ("gamma=0.95", "generated_maps=150")),
    # cpu_stack with one change, on its schedule (the 3 pose_stack seeds are the control).
    "stack_gamma90": Variant("cpu_stack", ("gamma=0.9",)),  # a horizon as short as the planner's discount (0.9)
    # stack_gamma90 with one change, on its schedule (the stack_gamma90 seeds are the control).
    "g90_n2": Variant("cpu_stack", ("gamma=0.9", "n_step=2")),  # 2-step returns (n=5 was behind n=3 in round 4)
    "g90_pose3": Variant("cpu_stack", ("gamma=0.9", "pose_radius=3")),  # the value map at the 49 poses within 3 moves
    "g90_support": Variant("cpu_stack", ("gamma=0.9", "v_min=-2", "v_max=20")),  # C51 atoms 0.44 apart, not 0.8 (γ 0.9's returns are small)
    "g90_no_entropy": Variant("cpu_stack", ("gamma=0.9", "entropy_divisor=inf")),  # litter reward only (Figure 15's ablation)
    # The two changes above together (both had led the control's validation early on).
    "g90_ne_support": Variant("cpu_stack", ("gamma=0.9", "entropy_divisor=inf", "v_min=-2", "v_max=20")),
    # Between the two rewards: no entropy term finds litter sooner, h = 25 more at the end (round 9).
    "g90_h100": Variant("cpu_stack", ("gamma=0.9", "entropy_divisor=100")),  # a quarter of the entropy reward
    # The paper's claims as one change to the best preset, cpu_no_entropy (round 9; its seeds are the control):
    "ne_terminal": Variant("cpu_no_entropy", ("collision_free=false",)),  # collisions end the episode (Figure 19)
    "ne_td_priority": Variant("cpu_no_entropy", ("priority=td",)),  # plain |TD| priorities instead of eq. 31
    "ne_linear_eps": Variant("cpu_no_entropy", ("exploration.mode=linear",)),  # linear epsilon instead of eq. 30
    # The deep residual torso (Figure 18) at the control's wall-clock: 1.7x slower per env step here, so 432k env
    # steps, exploration scaled with them (decay over half the run, off from 80% of it, as in the control).
    "ne_deep": Variant("cpu_no_entropy", ("torso=deep", "total_env_steps=432000", "decay_steps=216000",
                                          "off_step=345600")),
    # Twice the batch (128 instead of 64) on the control's schedule: the control's validation stops gaining from
    # 200k env steps on, and more env steps did not help (cpu_value_2h), so spend the two-hour budget on less
    # gradient noise per update instead (2.3x the control's cost per env step: experiments.bench_train).
    "ne_batch128": Variant("cpu_no_entropy", ("batch_size=128",)),
    # A second advantage term from one small network shared by all moves (networks.MoveHead): each move scored from
    # the cells, pose values and distance-weighted remaining reward around where it leads.
    "ne_move_head": Variant("cpu_no_entropy", ("move_head=true",)),
    # 4 of the 32 training envs act by the horizon-2 planner (agents.demos): demonstrations in the replay.
    "ne_demos4": Variant("cpu_no_entropy", ("demo_envs=4",)),
    # ne_move_head validated and saved as the moving average of its parameters (optimiser.policy_ema, mean age
    # 5000 updates = 80k env steps): single checkpoints' evaluations differ by up to 1.8 after 50 steps, and the
    # mean of the last two checkpoints' parameters was ahead of the last at step 400 in the three runs of round 13.
    "ne_move_head_ema": Variant("cpu_no_entropy", ("move_head=true", "policy_ema=0.9998")),
    # cpu_move_head (= ne_move_head_ema) with one change; its three seeds (round 14) are the control. The averaged
    # policy's seeds agree to +- 0.1-0.3, so one seed each says something. After 50 steps the validation stops
    # gaining from ~300k env steps on: buy a better optimum rather than more of the same.
    "mh_lr_half": Variant("cpu_move_head", ("lr=1.25e-4",)),  # half the learning rate (less noise per update)
    "mh_envs64": Variant("cpu_move_head", ("num_envs=64",)),  # twice the parallel envs, same replay ratio and updates
    # The deep residual torso (Figure 18) under the move head at the control's env steps (720k), not its wall-clock:
    # 1.7x slower per env step, about 1.8 hours beside another run; round 12 measured it at equal wall-clock only.
    "mh_deep": Variant("cpu_move_head", ("torso=deep",)),
    # Training episodes of 200 steps instead of 400 (validation still runs 400): twice the share of transitions from
    # the first 50 steps of an episode, where the move head is behind the look-ahead planners, and twice the maps.
    "mh_ep200": Variant("cpu_move_head", ("max_steps=200",)),
    "mh_ep300": Variant("cpu_move_head", ("max_steps=300",)),  # halfway: mh_ep200 found less at step 350 on the way
    # Both ends at once (EnvConfig.short_steps): each episode is drawn short or 400 steps long at its reset, the mix
    # chosen so the mean length is mh_ep200's 200 (its share of early-episode transitions); the long third or three
    # sevenths keep late-episode states (mh_ep200 never sees step 200 on and lost 0.5 at step 350).
    "mh_mix100": Variant("cpu_move_head", ("short_steps=100", "short_fraction=0.6667")),
    "mh_mix50": Variant("cpu_move_head", ("short_steps=50", "short_fraction=0.5714")),
    # The deep torso (mh_deep: behind the best planner at the fewest steps, ahead of it over 143-349) on mh_ep200's
    # 200-step episodes (ahead early).
    "mh_deep_ep200": Variant("cpu_move_head", ("torso=deep", "max_steps=200")),
    # The other way to spend the deep torso's compute: mh_ep200's shallow torso with twice the updates per env step
    # (replay ratio 1/8 instead of 1/16), at about mh_deep_ep200's wall-clock (experiments.bench_train).
    "mh_ep200_rr2": Variant("cpu_move_head", ("max_steps=200", "env_steps_per_update=8")),
    # mh_deep_ep200 (= cpu_deep_short) on 1.5x its env steps, exploration stretched with them, to spend the rest
    # of the two-hour budget (round 20: 63 minutes for 720k env steps; this: about 90 alone, round 21).
    "mh_deep_ep200_long": Variant("cpu_move_head", ("torso=deep", "max_steps=200", "total_env_steps=1080000",
                                                    "decay_steps=540000", "off_step=864000")),
    # mh_deep_ep200_long with the learning rate cosine-decayed to a tenth over its updates (value_lr_decay steadied
    # the late validations): round 21's longer run gained early and lost late; this asks whether a settled end keeps both.
    # Round 22 (one seed): it ends highest (62.7 at step 400) but finds 48.0 at step 100 (cpu_deep_short: 49.4).
    "mh_deep_long_decay": Variant("cpu_move_head", ("torso=deep", "max_steps=200", "total_env_steps=1080000",
                                                    "decay_steps=540000", "off_step=864000", "lr_final=2.5e-5")),
    # cpu_deep_short with each sampled transition mirrored in x, y or both at random (agents.symmetry): the map's
    # mirrors carry the env onto itself, so every stored transition stands for four (round 23).
    "mh_deep_mirror": Variant("cpu_deep_short", ("mirror=true",)),
    # cpu_mirror on round 21's schedule (1.5x the env steps, exploration stretched with them): the longer runs of
    # rounds 21-22 (one seed each) drew level with the horizon-4 planner from step 25-30, cpu_mirror from step 40.
    # Round 24, seed 0: no better (30.0 after 50 steps, behind some planner at 126 steps against cpu_mirror's 66-114).
    "mh_mirror_long": Variant("cpu_mirror", ("total_env_steps=1080000", "decay_steps=540000", "off_step=864000")),
    # cpu_mirror with the training envs acting on the mirror-averaged Q too (exploration.mirrored): the replay then
    # holds the moves of the policy validation plays rather than of one of its four estimates (round 25).
    # Round 25, two seeds: 29.7 after 50 steps, 0.3-0.7 below cpu_mirror over steps 25-66 on both, 0.1-0.2 above at 400.
    "mh_mirror_explore": Variant("cpu_mirror", ("mirrored=true",)),
    # cpu_mirror with a shorter horizon, gamma 0.8 (about 5 moves, the planners' 3-4 with discount 0.9): gamma
    # 0.97 -> 0.95 -> 0.9 each gained early (rounds 6-7), and the gaps left to the planners are all before step 140.
    # Round 26, seed 0: below all four cpu_mirror seeds at every step from 25 to 400 (28.7 after 50 steps, 62.1 at 400).
    "mh_mirror_g80": Variant("cpu_mirror", ("gamma=0.8",)),
    # The other side of gamma 0.9 on this preset (0.9 was chosen on the shallow cpu_stack, round 7).
    # Round 27, seed 0: 30.0 after 50 steps, but below all four cpu_mirror seeds from step 250 on (62.4 at 400).
    "mh_mirror_g95": Variant("cpu_mirror", ("gamma=0.95",)),
    # cpu_mirror on 3/4 of its env steps, exploration scaled with them: its seeds' validations level off by 500k,
    # and 3/4 of the time would bring a seed under two hours on the slowest instance seen (about 2.5 h there).
    # Round 28, two seeds (51-56 min): 29.4 after 50 steps, both below cpu_mirror over every range of steps.
    "mh_mirror_540k": Variant("cpu_mirror", ("total_env_steps=540000", "decay_steps=270000", "off_step=432000")),
    # cpu_mirror with the target network copied every 500 updates instead of 1000 (a knob no round had varied): with
    # gamma 0.9 and 3-step returns a value crosses its ~10-move horizon in 3-4 target copies, so halving the period
    # halves the updates that the first moves' targets wait on (the gaps left are all in the first 140 steps).
    # Round 29, seed 0: the highest validation of any run at 600k, but the final policy is below cpu_mirror's mean
    # over every range of steps (30.3 after 50 steps, 48.5 at 100, 62.5 at 400; behind some planner at 174 steps).
    "mh_mirror_tu500": Variant("cpu_mirror", ("target_update_period=500",)),
    # cpu_mirror with twice the replay capacity (320k transitions, 44% of the run instead of 22%) at the same replay
    # ratio: with n-step returns a larger buffer helped Rainbow (Fedus et al. 2020, "Revisiting fundamentals of
    # experience replay"), and no round had varied the capacity. Round 30, two seeds: behind some planner at 71 steps
    # (cpu_mirror's mean: 88), within 0.15 of cpu_mirror's mean everywhere and 0.1 ahead at 362-400. The third seed
    # ended below all four cpu_mirror seeds from step 250 on: three seeds are behind at 137 steps, below cpu_mirror's
    # mean over every range of steps.
    "mh_mirror_buf320": Variant("cpu_mirror", ("buffer_size=320000",)),
    # cpu_mirror validated and saved as a longer moving average of its parameters (policy_ema 0.9999, mean age 10k
    # updates = 160k env steps, instead of 5k): training never reads the average, so the runs train as cpu_mirror's,
    # and after 50 steps a run's validation still moves by 0.1-0.9 between neighbouring evaluations from 400k env
    # steps on (round 30), and cpu_mirror's four seeds' final policies by up to 1.0. The average starts from the
    # initial parameters with no bias correction, so 1.2% of their weight is left after 44k updates (0.9998: 0.01%).
    # Round 31.
    "mh_mirror_ema10k": Variant("cpu_mirror", ("policy_ema=0.9999",)),
    # The paper's claims (Table 1, Figures 15 and 19, eq. 30-31) as one change to cpu_value:
    "value_no_entropy": Variant("cpu_value", ("entropy_divisor=inf",)),  # no entropy reward (h -> inf)
    "value_h10": Variant("cpu_value", ("entropy_divisor=10",)),  # more entropy reward (the paper's h = 10 row)
    "value_deep": Variant("cpu_value", ("torso=deep",)),  # the deep residual torso (Figure 18: deep beats shallow)
    "value_terminal": Variant("cpu_value", ("collision_free=false",)),  # collisions end the episode (not collision-free)
    "value_td_priority": Variant("cpu_value", ("priority=td",)),  # plain |TD| priorities instead of eq. 31
    "value_linear_eps": Variant("cpu_value", ("exploration.mode=linear",)),  # linear epsilon instead of eq. 30
}


def overrides(variant: str) -> str:
    """How a variant differs from its preset, for the table."""
    preset, sets = VARIANTS[variant]
    extra = [s for s in sets if s not in SCHEDULE]
    return " ".join([f"{preset} preset", *(["study schedule"] if len(extra) < len(sets) else []), *extra])


def train_command(out: Path, variant: str, seed: int) -> list[str]:
    """The `experiments.train` command of one run (new or resumed)."""
    preset, sets = VARIANTS[variant]
    return run_command(run_dir(out, variant, seed), preset, [f"seed={seed}", *sets])


BASELINES = ("lawnmower", "greedy", "planner", "planner:3", "planner:4")  # the planner at horizons 2, 3, 4


def _litter(results) -> dict:
    """The mean litter found after each of STEPS, the mean curve over steps 0..T and each episode's curve
    (`per_map`, (episodes, T + 1): episode i is validation map i, the same litter and noise for every agent)."""
    found = np.asarray(results.litter_found)
    return dict(litter={str(t): results.row(t)["mean"] for t in STEPS}, curve=found.mean(axis=0).round(4).tolist(),
                per_map=found.round().astype(int).tolist())


def run_curve(path: Path, mirror: bool = False) -> dict:
    """Litter-found statistics of a run's final policy (`_litter`, cached in study_eval.json; a cache from before
    `per_map` was kept is used as it is: delete it to evaluate again and get the standard errors). `mirror`: the
    policy's Q averaged over the map's mirrors whatever the run's `network.mirror_acting` (study_eval_mirror.json)."""
    cache = path / ("study_eval_mirror.json" if mirror else "study_eval.json")
    if cache.exists() and "curve" in json.loads(cache.read_text()):
        return json.loads(cache.read_text())
    from agents.evaluation import evaluate
    from agents.policies import with_breaker
    from agents.runs import load_config, policy_from_run, validation_maps

    validation = validation_maps(load_config(path))
    policy, params = policy_from_run(path, mirror=True if mirror else None)
    results = evaluate(with_breaker(policy), params, validation, episodes=40, seed=0)
    metrics = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
    record = dict(
        env_steps=metrics[-1]["env_steps"], updates=metrics[-1]["updates"],
        minutes=sum(m["chunk_seconds"] for m in metrics) / 60.0,
        **_litter(results),
    )
    cache.write_text(json.dumps(record, indent=1))
    return record


def baseline_config(config):
    """`config` with the env's reward divisors back at their defaults: the planner maximises the reward, so a
    variant's reward override would change the baseline, not only the learner."""
    from agents.config import EnvConfig

    default = EnvConfig()
    env = dataclasses.replace(config.env, litter_divisor=default.litter_divisor, entropy_divisor=default.entropy_divisor)
    return dataclasses.replace(config, env=env)


def baselines(config, names=BASELINES) -> dict:
    """{name: agents.evaluation.Results} of the built-in agents `names` on `config`'s validation maps
    (README protocol: 40 episodes, seed 0, no oscillation breaker; the default rewards, `baseline_config`)."""
    from agents.evaluation import evaluate
    from agents.policies import builtin_policy
    from agents.runs import validation_maps

    config = baseline_config(config)
    validation = validation_maps(config)
    params = config.env.eval_params()
    return {name: evaluate(builtin_policy(name, params), params, validation, episodes=40, seed=0) for name in names}


def baseline_curves(out: Path, run: Path, names=BASELINES) -> dict[str, dict]:
    """`baselines` `names` on the same maps, litter and noise as `run`'s evaluation, cached in OUT/baselines.json
    (a baseline the cache lacks is evaluated and added)."""
    from agents.provenance import differences, environment

    cache = out / "baselines.json"
    records = json.loads(cache.read_text()) if cache.exists() else {}
    made_with = records.pop("environment", None) if records else environment()  # a new cache: what makes it now
    if any(name in records for name in names):
        changed = differences(made_with, environment()) if made_with else ["it records nothing of what made it"]
        if changed:
            print(f"warning: {cache} may not be what this code on this machine gives ({'; '.join(changed)}): a "
                  "planner's near-tied argmax can go the other way; delete it to evaluate them again", flush=True)
    missing = [name for name in names if name not in records]
    if missing:
        from agents.runs import load_config

        records |= {name: _litter(results) for name, results in baselines(load_config(run), missing).items()}
        cache.write_text(json.dumps(records | ({"environment": made_with} if made_with else {})))
    return {name: records[name] for name in names}


def ppo_runs(paths: list[Path]) -> dict[str, dict]:
    """{"PPO <network>, <policy>": {curves (runs, T + 1), env_steps, minutes}} of `experiments.train_ppo` runs."""
    groups: dict[str, dict] = {}
    for path in paths:
        network = json.loads((path / "config.json").read_text())["network"]
        summary = json.loads((path / "summary.json").read_text())
        for agent, record in json.loads((path / "eval" / "metrics.json").read_text())["agents"].items():
            group = groups.setdefault(f"PPO {network}, {agent}", dict(curves=[], env_steps=[], minutes=[]))
            group["curves"].append(record["curve_mean"])
            group["env_steps"].append(summary["env_steps"])
            group["minutes"].append(summary["train_seconds"] / 60.0)
    return {name: {**g, "curves": np.array(g["curves"])} for name, g in groups.items()}


def evaluated_agents(paths: list[Path]) -> dict[str, dict]:
    """{"<agent> (<overrides>)": {litter: {step: mean}, curve, per_map}} of `experiments.evaluate` records
    (metrics.json; per_map from the curves_<agent>.csv beside it, where there is one)."""
    from agents.reports import read_curves_csv, safe_name

    found = {}
    for path in map(Path, paths):
        record = json.loads(path.read_text())
        overrides = ", ".join(f"{k}={v}" for k, v in record["config"].get("overrides", {}).items())
        for agent, result in record["agents"].items():
            curve, csv = result["curve_mean"], path.parent / f"curves_{safe_name(agent)}.csv"
            found[f"{agent} ({overrides})" if overrides else agent] = dict(
                litter={str(t): curve[t] for t in STEPS}, curve=curve,
                **(dict(per_map=read_curves_csv(csv).tolist()) if csv.exists() else {}))
    return found


def _mean_std(values) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values):.1f}"


def earlier_curves(path: Path) -> dict[str, np.ndarray]:
    """The learners' curves of an earlier report's study_curves.json (its baselines, `--planners` ones
    included, are left out: they are evaluated or given again here)."""
    return {name: np.array(c) for name, c in json.loads(path.read_text()).items()
            if name.split(" (")[0] not in BASELINES}  # "planner:4 (entropy_divisor=inf)" too


def report(out: Path, variants: list[str], seeds: list[int], ppo: list[Path] = (),
           earlier: dict[str, np.ndarray] | None = None, planners: list[Path] = (), mirror: bool = False) -> str:
    """Markdown table, one row per variant (and with `mirror` one more, "<variant>+mirror": the same runs acting
    on Q averaged over the map's mirrors, `run_curve`), PPO group and earlier learner curve (`earlier_curves`,
    whose runs need not be here): mean +- std over its finished seeds / runs; then the baselines (BASELINES and the
    agents of the `planners` records, `evaluated_agents`), and each learner against each baseline
    (`agents.reports.baseline_table`)."""
    from agents.reports import baseline_table

    header = ("| variant | overrides | seeds | " + " | ".join(f"@{t}" for t in STEPS)
              + " | env steps | updates | train min |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    curves, per_map, first_run = {}, {}, None  # per_map: (runs, maps, T + 1) where every run has it
    for variant, mirrored in [(v, m) for v in variants for m in (False, True)[:1 + mirror]]:
        paths = [run_dir(out, variant, s) for s in seeds if finished(run_dir(out, variant, s))]
        runs = [run_curve(path, mirrored) for path in paths]
        if not runs:
            continue
        first_run, name = first_run or paths[0], variant + ("+mirror" if mirrored else "")
        curves[f"{name} ({len(runs)} seeds)"] = np.array([r["curve"] for r in runs])
        if all("per_map" in r for r in runs):
            per_map[f"{name} ({len(runs)} seeds)"] = np.array([r["per_map"] for r in runs])
        cells = [_mean_std([r["litter"][str(t)] for r in runs]) for t in STEPS]
        mean = lambda key: np.mean([r[key] for r in runs])
        lines.append(f"| {name} | {overrides(variant)} | {len(runs)} | "
                     + " | ".join(cells) + f" | {mean('env_steps'):.0f} | {mean('updates'):.0f} | {mean('minutes'):.0f} |")
    for name, group in ppo_runs(list(ppo)).items():
        curves[f"{name} ({len(group['curves'])} seeds)"] = group["curves"]
        lines.append(f"| {name} | (experiments.train_ppo) | {len(group['curves'])} | "
                     + " | ".join(_mean_std(group["curves"][:, t]) for t in STEPS)
                     + f" | {np.mean(group['env_steps']):.0f} | – | {np.mean(group['minutes']):.0f} |")
    for name, values in (earlier or {}).items():
        if name not in curves:
            curves[name] = values
            lines.append(f"| {name} | (earlier report) | {len(values)} | "
                         + " | ".join(_mean_std(values[:, t]) for t in STEPS) + " | – | – | – |")
    evaluated = evaluated_agents(list(planners))  # a record without overrides stands in for BASELINES' names
    builtin = [name for name in BASELINES if name not in evaluated]
    references = (baseline_curves(out, first_run, builtin) if first_run is not None else {}) | evaluated
    for name, record in references.items():
        cells = " | ".join(f"{record['litter'][str(t)]:.1f}" for t in STEPS)
        lines.append(f"| (baseline) {name} | – | – | {cells} | – | – | – |")
        curves[name] = np.array([record["curve"]])
        if "per_map" in record:
            per_map[name] = np.array([record["per_map"]])
    out.mkdir(parents=True, exist_ok=True)
    if curves:
        from agents.plots import plot_litter_overlay

        plot_litter_overlay(curves, out / "study.png")
        (out / "study_curves.json").write_text(json.dumps({name: c.round(3).tolist() for name, c in curves.items()}))
    text = ("\n".join(lines) + "\n\n" + baseline_table(curves, list(references), per_map)
            + validation_table(out, variants, seeds))
    (out / "study.md").write_text(text)
    return text


def validation_table(out: Path, variants: list[str], seeds: list[int]) -> str:
    """Periodic validation (eval.jsonl: after 50 steps / at the end) of every run, finished or not, by env steps."""
    curves = {}
    for variant in variants:
        for seed in seeds:
            path = run_dir(out, variant, seed) / "eval.jsonl"
            if path.exists():
                records = [json.loads(line) for line in path.read_text().splitlines()]
                curves[f"{variant}_s{seed}"] = {r["env_steps"]: r for r in records}
    if not curves:
        return ""
    steps = sorted({s for curve in curves.values() for s in curve})
    lines = ["| run | " + " | ".join(f"{s // 1000}k" for s in steps) + " |", "|" + "---|" * (len(steps) + 1)]
    for name, curve in curves.items():
        cells = [f"{curve[s]['after_50']['mean']:.1f} / {curve[s]['end']['mean']:.1f}" if s in curve else "–"
                 for s in steps]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "Validation during training (after 50 steps / at step 400, 40 held-out maps):\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="study directory (one run directory per variant and seed)")
    parser.add_argument("--variants", nargs="+", required=True, choices=list(VARIANTS),
                        help="variants: a preset and its overrides (VARIANTS)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at the same time")
    parser.add_argument("--report", action="store_true", help="only evaluate finished runs and print the table")
    parser.add_argument("--ppo", nargs="+", type=Path, default=[], metavar="RUN",
                        help="experiments.train_ppo run directories to add to the table and the plot")
    parser.add_argument("--planners", nargs="+", type=Path, default=[], metavar="METRICS",
                        help="experiments.evaluate records (metrics.json) whose agents join the baselines")
    parser.add_argument("--mirror", action="store_true",
                        help="also report each variant acting on Q averaged over the map's mirrors (agents.symmetry)")
    parser.add_argument("--earlier", type=Path, metavar="CURVES",
                        help="an earlier report's study_curves.json: its learners' curves join the table and the plot")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        exit_with_error(f"--jobs must be >= 1, got {args.jobs}")
    missing = [str(path) for path in args.ppo if not (path / "summary.json").exists()]
    if missing:
        exit_with_error(f"--ppo: not a finished experiments.train_ppo run (no summary.json): {', '.join(missing)}")
    missing = [str(path) for path in args.planners if not path.is_file()]
    if missing:
        exit_with_error(f"--planners: no such file: {', '.join(missing)}")
    if args.earlier is not None and not args.earlier.is_file():
        exit_with_error(f"--earlier: no such file: {args.earlier}")
    out = Path(args.out)
    failed = [] if args.report else train_all(
        {run_dir(out, v, s): train_command(out, v, s) for v in args.variants for s in args.seeds}, args.jobs)
    earlier = earlier_curves(args.earlier) if args.earlier is not None else None
    print(report(out, args.variants, args.seeds, args.ppo, earlier, args.planners, args.mirror), end="")
    exit_if_failed(failed)


if __name__ == "__main__":
    main()
