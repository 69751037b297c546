"""experiments.bench_train's timing: the rows take turns round by round, and each row's figure is its median."""

from __future__ import annotations

from types import SimpleNamespace

from experiments.bench_train import interleaved_seconds


def test_rows_take_turns_and_a_slow_round_does_not_move_the_medians():
    """Two fake runs on a fake clock: blocks run in turns (run 0 act, run 0 train, run 1 act, ... per round), each
    call advances the state, and the medians are the blocks' durations although round 1 runs 5x slower."""
    now, calls = [0.0], []
    per_block = {(0, "act"): 1.0, (0, "train"): 2.0, (1, "act"): 3.0, (1, "train"): 4.0}
    blocks, rounds = 3, 3

    def block(run, kind):
        def fn(state):
            round_ = len([c for c in calls if c == (run, kind)]) // blocks
            calls.append((run, kind))
            now[0] += per_block[run, kind] * (5.0 if round_ == 1 else 1.0)
            return state + 1, None
        return fn

    runs = [(SimpleNamespace(act_block=block(i, "act"), train_block=block(i, "train")), 10 * i) for i in (0, 1)]
    states, seconds = interleaved_seconds(runs, blocks=blocks, rounds=rounds, clock=lambda: now[0])
    one_round = [(run, kind) for run in (0, 1) for kind in ("act", "train") for _ in range(blocks)]
    assert calls == one_round * rounds
    assert states == [2 * blocks * rounds, 10 + 2 * blocks * rounds]
    assert seconds == [(1.0, 2.0), (3.0, 4.0)]
