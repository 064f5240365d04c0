"""Training: two stages, exact resume after a kill, two-process DDP, and clear errors."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import warnings

import pytest
import torch
from PIL import Image

from predzoo.checkpoints import BEST, LAST, load_checkpoint
from predzoo.cli import main
from predzoo.data.dataset import make_loader
from predzoo.errors import PluginError, PredzooError
from predzoo.run_config import RunConfig
from predzoo.training.tensorboard import EVENTS_DIR
from predzoo.training.trainer import CURVES, train

TINY = RunConfig(
    encoder="gat2",
    decoder="pgp",
    pretrain_epochs=1,
    finetune_epochs=2,
    batch_size=16,
    train_limit=48,
    val_limit=32,
    train_samples=40,
    eval_samples=40,
)


@pytest.fixture(scope="module")
def caches(fixture_caches):
    return fixture_caches


@pytest.fixture(scope="module")
def uninterrupted(caches, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "full"
    return train(TINY, *caches, out), out


def test_training_runs_both_stages_and_keeps_the_best(uninterrupted):
    result, out = uninterrupted
    assert [h["stage"] for h in result.history] == ["pretrain", "finetune", "finetune"]
    assert (out / LAST).is_file() and (out / BEST).is_file() and (out / "log.jsonl").is_file()
    best = load_checkpoint(out / BEST)
    assert best["epoch"] == result.best_epoch
    assert result.best_metric == min(h["val_minADE_10"] for h in result.history)
    assert all(h["train_bc"] > 0 for h in result.history)


def test_a_run_writes_its_learning_curves(uninterrupted):
    result, out = uninterrupted
    with Image.open(out / CURVES) as png:
        assert png.format == "PNG" and png.size[0] > 600
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / EVENTS_DIR))
    events.Reload()
    assert {"train/total", "train/bc", "val/minADE_10"} <= set(events.Tags()["scalars"])
    logged = [e.value for e in events.Scalars("val/minADE_10")]
    assert logged == pytest.approx([h["val_minADE_10"] for h in result.history])


def test_resume_after_a_kill_ends_exactly_like_an_uninterrupted_run(caches, uninterrupted, tmp_path):
    result, full_out = uninterrupted
    out = tmp_path / "killed"

    def kill_after_first_epoch(event):
        if event["event"] == "epoch" and event["epoch"] == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(TINY, *caches, out, on_event=kill_after_first_epoch)
    assert load_checkpoint(out / LAST)["epoch"] == 0
    with pytest.raises(PredzooError, match="--resume"):
        train(TINY, *caches, out)
    # a checkpoint from before the optimiser ran over all parameters at once: resumed, it does again
    ckpt = torch.load(out / LAST, weights_only=False)
    for group in ckpt["optimizer"]["param_groups"]:
        group["foreach"] = None
    torch.save(ckpt, out / LAST)
    resumed = train(TINY, *caches, out, resume=True)
    assert resumed.history == result.history
    a, b = load_checkpoint(out / LAST)["model"], load_checkpoint(full_out / LAST)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(g["foreach"] is True for g in load_checkpoint(out / LAST)["optimizer"]["param_groups"])


def test_a_checkpoint_of_another_model_is_refused(caches, uninterrupted):
    _, out = uninterrupted
    other = RunConfig(**{**TINY.to_dict(), "decoder": "mtp"})
    with pytest.raises(PredzooError, match="belongs to another run"):
        train(other, *caches, out, resume=True)
    with pytest.raises(PredzooError, match="no checkpoint"):
        load_checkpoint(out / "missing.pt")
    (out / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PredzooError, match="cannot be read"):
        load_checkpoint(out / "junk.pt")


@pytest.mark.slow
def test_two_process_training_writes_a_loadable_rank0_checkpoint(caches, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "PREDZOO_DISABLE_PLUGIN_AUTOLOAD": "1", "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
        "-m", "predzoo", "train", "--budget", "tiny", "--pretrain-epochs", "1", "--finetune-epochs", "1",
        "--num-samples", "20", "--train-cache", str(caches[0]), "--val-cache", str(caches[1]), "--out", str(out),
    ]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = load_checkpoint(out / LAST)
    assert ckpt["epoch"] == 1 and len(ckpt["history"]) == 2
    lines = (out / "log.jsonl").read_text().splitlines()
    assert len(lines) == 2, "only rank 0 may write the log"


def test_the_log_dates_each_epoch_by_the_wall_clock(uninterrupted):
    """``finished_at`` closes a killed leaderboard attempt's span (``killed_attempt``) where file times
    cannot, in a run folder copied or checked out from git."""
    import json
    import time

    result, out = uninterrupted
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    ends = [record["finished_at"] for record in log]
    assert len(ends) == len(result.history) == 3
    assert ends == sorted(ends) and time.time() - 3600 < ends[0] <= ends[-1] <= time.time()


def test_run_reports_a_bad_dataroot_in_one_line(tmp_path, capsys):
    assert main(["run", "--dataroot", str(tmp_path / "nowhere"), "--out", str(tmp_path / "runs")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_patience_is_counted_in_fine_tuning_epochs_since_the_best():
    run = RunConfig(pretrain_epochs=2, finetune_epochs=10, patience=3)
    assert not run.patience_exhausted(1, 0)  # still pre-training
    assert not run.patience_exhausted(3, 1)  # two fine-tuning epochs without a better one
    assert run.patience_exhausted(4, 1)  # three: epochs 2, 3, 4 (best before fine-tuning began)
    assert not run.patience_exhausted(6, 4) and run.patience_exhausted(7, 4)
    assert not RunConfig(patience=0).patience_exhausted(100, 0)
    # runs without early stopping keep the digests they had before the option existed
    # digests computed by main@ec458be, before the field existed
    assert RunConfig().digest() == "9cbd5a86f572d5cd" != RunConfig(patience=2).digest()
    assert RunConfig(decoder="mtp", seed=2).digest() == "c6e3451afea3fa28"


def test_a_checkpoint_written_before_a_field_existed_still_resumes(caches, uninterrupted, tmp_path):
    _, out = uninterrupted
    ckpt = torch.load(out / LAST, weights_only=False)
    ckpt["run"].pop("patience")  # as written before early stopping existed
    torch.save(ckpt, tmp_path / LAST)
    assert load_checkpoint(tmp_path / LAST, TINY)["epoch"] == ckpt["epoch"]
    with pytest.raises(PredzooError, match="differing: patience"):
        load_checkpoint(tmp_path / LAST, RunConfig(**{**TINY.to_dict(), "patience": 3}))


def test_early_stopping_ends_the_run_and_a_resume_stays_stopped(caches, tmp_path, monkeypatch):
    import predzoo.training.trainer as trainer

    scores = iter([5.0, 4.0, 4.5, 4.6, 3.0, 3.0, 3.0])  # best after epoch 1, then worse twice
    real = trainer.validate

    def fake_validate(*args, **kwargs):
        metrics = real(*args, **kwargs)
        return {**metrics, "minADE_10": next(scores)}

    monkeypatch.setattr(trainer, "validate", fake_validate)
    run = RunConfig(**{**TINY.to_dict(), "pretrain_epochs": 1, "finetune_epochs": 6, "patience": 2})
    events = []
    result = train(run, *caches, tmp_path / "run", on_event=events.append)
    assert [r["epoch"] for r in result.history] == [0, 1, 2, 3]
    assert result.best_epoch == 1
    assert {"event": "stopped", "epoch": 3, "best_epoch": 1} in events
    again = train(run, *caches, tmp_path / "run", resume=True)
    assert len(again.history) == 4


def test_cosine_schedule_anneals_over_both_stages_and_step_runs_keep_their_digests():
    from predzoo.training.trainer import _scheduler

    run = RunConfig(pretrain_epochs=2, finetune_epochs=8, lr=1e-3, lr_schedule="cosine", lr_min_ratio=0.01)
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=run.lr)
    sched = _scheduler(run, opt)
    rates = []
    for _ in range(run.epochs):  # the rate each epoch trains at
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert rates[0] == pytest.approx(1e-3)
    assert all(a > b for a, b in itertools.pairwise(rates)), rates
    # half a cosine from lr towards 1e-5 over the 10 epochs: epoch 5 sits at the midpoint
    assert rates[5] == pytest.approx(1e-5 + (1e-3 - 1e-5) / 2)
    assert rates[-1] < 0.05 * rates[0]
    # the schedule is part of the digest, but step-decay runs keep the digests of before it existed
    assert run.digest() != RunConfig(pretrain_epochs=2, finetune_epochs=8, lr=1e-3).digest()
    assert RunConfig(lr_min_ratio=0.5).digest() == RunConfig().digest() == "9cbd5a86f572d5cd"
    with pytest.raises(PluginError, match="unknown lr_schedule 'linear'"):
        RunConfig.from_dict({"lr_schedule": "linear"})


def test_schedule_summary_names_epochs_rate_schedule_and_samples():
    cosine = RunConfig(pretrain_epochs=8, finetune_epochs=22, lr=1e-3, lr_schedule="cosine")
    assert cosine.schedule_summary() == "8 + 22 epochs, adam at 0.001, cosine to 1e-05, batch 32"
    step = RunConfig(lr=1e-3, lr_step_epochs=10, train_samples=200, eval_samples=1000)
    assert (
        step.schedule_summary()
        == "4 + 8 epochs, adam at 0.001, ×0.5 every 10 epochs, batch 32; 200 / 1000 samples"
    )
    assert "0.0001, constant" in RunConfig().schedule_summary()
    assert "×0.5 every 10 epochs" in RunConfig(optimizer="adamw_step").schedule_summary()


def test_a_cosine_run_resumed_after_a_kill_follows_the_same_rates(caches, tmp_path):
    run = RunConfig(**{**TINY.to_dict(), "lr": 1e-3, "lr_schedule": "cosine"})
    full = train(run, *caches, tmp_path / "full")
    rates = [h["lr"] for h in full.history]  # each epoch's own rate: the first is the initial one
    assert rates[0] == 1e-3 and all(a > b for a, b in itertools.pairwise(rates)), rates

    def kill_after_first_epoch(event):
        if event["event"] == "epoch" and event["epoch"] == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(run, *caches, tmp_path / "killed", on_event=kill_after_first_epoch)
    resumed = train(run, *caches, tmp_path / "killed", resume=True)
    assert resumed.history == full.history
    a, b = (load_checkpoint(tmp_path / d / LAST)["model"] for d in ("killed", "full"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_checkpoint_without_the_lane_yaw_marker_warns_and_one_of_another_convention_is_refused(
    uninterrupted, tmp_path
):
    _, out = uninterrupted
    ckpt = torch.load(out / LAST, weights_only=False)
    assert ckpt["node_yaw"] == "relative"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_checkpoint(out / LAST)  # the current convention: no warning
    old = {k: v for k, v in ckpt.items() if k != "node_yaw"}
    torch.save(old, tmp_path / "old.pt")
    with pytest.warns(UserWarning, match="records no lane-yaw convention"):
        load_checkpoint(tmp_path / "old.pt")
    torch.save({**ckpt, "node_yaw": "agent_frame"}, tmp_path / "other.pt")
    with pytest.raises(PredzooError, match="trained on lane yaw 'agent_frame'"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(PluginError, match="lr_min_ratio"):
        RunConfig.from_dict({"lr_min_ratio": 1.5})


@pytest.mark.parametrize(("device", "pinned"), [("cpu", False), ("cuda", True)])
def test_batches_are_pinned_for_a_gpu_only(caches, tmp_path, monkeypatch, device, pinned):
    """Pinned host memory makes the trainer's non-blocking copies to a GPU asynchronous; on the
    CPU it would only cost a copy. Checked on the loaders ``train`` builds (no GPU needed here)."""
    import predzoo.training.trainer as trainer

    built = []

    class Built(Exception):
        pass

    def spy(*args, **kwargs):
        built.append(kwargs.get("pin_memory", False))
        if len(built) == 2:  # the training and the validation loader
            raise Built
        return make_loader(*args, **kwargs)

    monkeypatch.setattr(trainer, "make_loader", spy)
    with pytest.raises(Built):
        train(TINY, *caches, tmp_path / "run", device=device)
    assert built == [pinned, pinned]
    loader = make_loader(torch.utils.data.TensorDataset(torch.zeros(2)), pin_memory=True)
    assert loader.pin_memory


@pytest.mark.parametrize(("device", "pinned"), [("cpu", False), ("cuda", True)])
def test_scoring_batches_are_pinned_for_a_gpu_only(caches, monkeypatch, device, pinned):
    """The scoring loop of ``run``, ``evaluate`` and the leaderboard collates like training's loaders."""
    import predzoo.evaluation.scoring as report
    from predzoo.data.dataset import CacheDataset

    built = []

    class Built(Exception):
        pass

    def spy(*args, **kwargs):
        built.append(kwargs.get("pin_memory", False))
        raise Built

    monkeypatch.setattr(report, "make_loader", spy)
    with pytest.raises(Built):
        report.score(None, CacheDataset(caches[1]), 0, device=device)
    assert built == [pinned]
