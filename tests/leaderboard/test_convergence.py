"""Convergence of leaderboard runs (``predzoo.leaderboard.convergence``) and the report's training section."""

from __future__ import annotations

import json
import math

import pytest

from predzoo.leaderboard.convergence import read_convergence, relative_spread, sweep_time


def write_log(run_dir, values, stages=None):
    run_dir.mkdir(parents=True, exist_ok=True)
    stages = stages or ["finetune"] * len(values)
    lines = [
        json.dumps({"epoch": i, "stage": st, "val_minADE_10": v, "train_total": 1.0})
        for i, (v, st) in enumerate(zip(values, stages, strict=True))
    ]
    (run_dir / "log.jsonl").write_text("\n".join(lines) + "\n")
    return run_dir


def test_a_curve_still_falling_at_the_end_has_not_flattened(tmp_path):
    # 10 epochs: the last fifth is epochs 8 and 9; the best up to epoch 7 is 2.0, the final best 1.5
    values = [4.0, 3.0, 2.5, 2.2, 2.1, 2.05, 2.02, 2.0, 1.8, 1.5]
    conv = read_convergence(write_log(tmp_path / "r", values, ["pretrain"] * 3 + ["finetune"] * 7))
    assert conv.best_epoch == 9 and conv.best == 1.5
    assert conv.last_fifth_gain == pytest.approx((2.0 - 1.5) / 1.5)
    assert not conv.flat and conv.finetune_start == 3


def test_a_flat_curve_and_a_best_epoch_before_the_last_fifth(tmp_path):
    values = [3.0, 2.0, 1.5, 1.2, 1.19, 1.2, 1.21, 1.2, 1.195, 1.2]
    conv = read_convergence(write_log(tmp_path / "r", values))
    assert conv.best_epoch == 4 and conv.last_fifth_gain == 0.0 and conv.flat
    assert conv.finetune_start is None  # fine-tuning from the first epoch: no stage switch to mark


def test_missing_corrupt_or_metricless_logs_give_none(tmp_path):
    assert read_convergence(tmp_path / "nothing") is None
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "log.jsonl").write_text("{not json\n")
    assert read_convergence(tmp_path / "bad") is None
    assert read_convergence(write_log(tmp_path / "nan", [math.nan, math.nan])) is None


def test_the_last_fifth_has_at_least_one_epoch_and_epochs_are_placed_by_number(tmp_path):
    conv = read_convergence(write_log(tmp_path / "two", [3.0, 1.0]))  # a 2-epoch run: the last epoch
    assert conv.last_fifth_gain == pytest.approx(2.0) and not conv.flat
    assert math.isnan(read_convergence(write_log(tmp_path / "one", [2.0])).last_fifth_gain)
    # a run killed between its checkpoint and its log line skips an epoch; a resumed one may log one twice
    run = write_log(tmp_path / "gap", [3.0, 2.0, 1.0])
    lines = (run / "log.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    records[2]["epoch"] = 3
    records.append({"epoch": 3, "stage": "finetune", "val_minADE_10": 0.9})
    (run / "log.jsonl").write_text("\n".join(map(json.dumps, records)) + "\n")
    conv = read_convergence(run)
    assert conv.best_epoch == 3 and conv.best == 0.9 and len(conv.curve) == 4 and math.isnan(conv.curve[2])


def write_status(run_dir, started, finished, wall_s, spans=None):
    run_dir.mkdir(parents=True, exist_ok=True)
    status = {"state": "done", "started": started, "finished": finished, "wall_s": wall_s}
    if spans is not None:
        status["spans"] = spans
    (run_dir / "status.json").write_text(json.dumps(status))
    return run_dir


def test_sweep_time_is_the_union_of_every_attempt_of_every_run(tmp_path):
    runs = [
        write_status(tmp_path / "a", 0.0, 100.0, 100.0),  # two runs side by side (no spans: older) ...
        write_status(tmp_path / "b", 10.0, 120.0, 110.0),
        # ... one killed in the first sitting (0–50 s) and finished in a second (1000–1050 s)
        write_status(tmp_path / "c", 1000.0, 1050.0, 100.0, spans=[[0.0, 50.0], [1000.0, 1050.0]]),
        tmp_path / "missing",
    ]
    (tmp_path / "missing").mkdir()
    clock = sweep_time(runs)
    assert clock.wall_s == pytest.approx(120.0 + 50.0)  # the gap between sittings does not count
    assert clock.runs == 3
    assert sweep_time([tmp_path / "missing"]) is None


def test_a_killed_attempt_is_closed_at_its_last_training_write(tmp_path):
    """A worker killed without a word leaves ``running``; the next attempt closes its span at the last
    time training wrote its log or checkpoints (not at files the runner rewrites on relaunch)."""
    import os

    from predzoo.leaderboard.worker import killed_attempt

    run = tmp_path / "r"
    run.mkdir()
    (run / "log.jsonl").write_text("{}\n")
    os.utime(run / "log.jsonl", (500.0, 500.0))
    (run / "spec.json").write_text("{}")  # rewritten at relaunch: now
    status = {"state": "running", "started": 100.0, "spans": [[0.0, 50.0]]}
    assert killed_attempt(run, status) == [100.0, 500.0]
    assert killed_attempt(run, {**status, "state": "interrupted"}) is None


def test_a_killed_attempt_is_closed_at_its_last_logged_epoch_not_at_a_copy_s_times(tmp_path):
    """A run folder copied or checked out (a sweep over several sittings) has fresh modification times;
    the span ends at the ``finished_at`` of the attempt's last epoch, which the trainer logs."""
    from predzoo.leaderboard.worker import killed_attempt

    run = tmp_path / "r"
    run.mkdir()
    epochs = [{"epoch": 0, "finished_at": 90.0}, {"epoch": 1, "finished_at": 160.0}, {"epoch": 2}]
    (run / "log.jsonl").write_text("\n".join(map(json.dumps, epochs)) + "\n{torn li")
    (run / "last.pt").write_text("")  # written now, long after the attempt died
    status = {"state": "running", "started": 100.0}
    assert killed_attempt(run, status) == [100.0, 160.0]  # epoch 0 belongs to an earlier attempt
    assert killed_attempt(run, {**status, "started": 170.0}) is None  # killed within its first epoch


def test_relative_spread_of_the_seeds_best_values():
    assert relative_spread([1.2, 1.3, 1.25]) == pytest.approx(0.1 / 1.25)
    assert relative_spread([1.2]) is None and relative_spread([]) is None
