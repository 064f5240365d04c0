"""Hostile and broken inputs to training and scoring: a checkpoint never runs code, ``--out`` never
damages a folder that is not a run of the same config, NaN never scores as a hit, a full disk leaves no
temporaries, and a run that cannot start creates nothing. Each is one line on stderr and exit status 1.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import pickle
import shlex
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from predzoo.checkpoints import BEST, LAST, build_model, load_checkpoint, load_model, plain_data, save_atomic
from predzoo.cli import main
from predzoo.errors import CheckpointError, StorageError, TrainingError
from predzoo.evaluation.metrics import displacement_metrics, nearest_lanes
from predzoo.model.predictor import Predictor
from predzoo.run_config import RunConfig
from predzoo.synth.fixture import VERSION
from predzoo.training.trainer import RUN_JSON, train

TINY = RunConfig(
    encoder="gat2",
    decoder="pgp",
    pretrain_epochs=1,
    finetune_epochs=1,
    batch_size=16,
    train_limit=48,
    val_limit=32,
    train_samples=20,
    eval_samples=20,
)


@pytest.fixture(scope="module")
def caches(fixture_caches):
    return fixture_caches


@pytest.fixture(scope="module")
def trained(caches, tmp_path_factory):
    """A run folder trained by ``predzoo train`` on the tiny budget."""
    out = tmp_path_factory.mktemp("trained") / "run"
    assert main(train_argv(caches, out)) == 0
    return out


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("PREDZOO_HOME", str(tmp_path / "home"))
    return tmp_path / "home"


def train_argv(caches: tuple[Path, Path], out: Path, *extra: str) -> list[str]:
    """``predzoo train`` on the tiny budget, one epoch of each stage, few samples."""
    return [
        "train", "--budget", "tiny", "--pretrain-epochs", "1", "--finetune-epochs", "1",
        "--num-samples", "20", "--train-cache", str(caches[0]), "--val-cache", str(caches[1]),
        "--out", str(out), *extra,
    ]  # fmt: skip


def error_line(err: str) -> str:
    """The one error line of a command's stderr (progress bars may print around it)."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    return lines[0]


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------------------- checkpoints run no code


class RunsCode:
    """An object whose unpickling runs a shell command: what a hostile ``best.pt`` would hold."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def write_hostile(kind: str, path: Path, marker: Path, good: Path) -> None:
    """A file at ``path`` that is not a plain predzoo checkpoint, of the given kind."""
    if kind == "torch_pickle_payload":  # a real checkpoint with an object that runs code inside
        ckpt = torch.load(good, weights_only=True)
        torch.save({**ckpt, "payload": RunsCode(marker)}, path)
    elif kind == "plain_pickle_payload":
        path.write_bytes(pickle.dumps({"model": {}, "run": {}, "payload": RunsCode(marker)}, protocol=2))
    elif kind == "truncated":
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "zip_of_something_else":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("notes/readme.txt", "hello")
    else:
        raise AssertionError(kind)


HOSTILE = ("torch_pickle_payload", "plain_pickle_payload", "truncated", "zip_of_something_else")


@pytest.mark.parametrize("kind", HOSTILE)
def test_evaluate_refuses_a_checkpoint_that_is_not_plain_data_and_runs_none_of_it(
    kind, trained, caches, tmp_path, capsys
):
    run = copy_run(trained, tmp_path / "run")
    marker = tmp_path / "PAYLOAD_RAN"
    write_hostile(kind, run / BEST, marker, trained / BEST)
    assert main(["evaluate", "--run", str(run), "--cache", str(caches[1])]) == 1
    line = error_line(capsys.readouterr().err)
    assert str(run / BEST) in line
    assert not marker.exists(), "loading the checkpoint ran its code"
    if kind == "torch_pickle_payload":  # an older predzoo never pickled that: no convert hint for it
        assert "posix.system" in line and "do not convert it" in line


@pytest.mark.parametrize("kind", ["torch_pickle_payload", "truncated"])
def test_train_resume_refuses_a_hostile_last_checkpoint(kind, trained, caches, tmp_path, capsys):
    run = copy_run(trained, tmp_path / "run")
    marker = tmp_path / "PAYLOAD_RAN"
    write_hostile(kind, run / LAST, marker, trained / LAST)
    before = (run / "log.jsonl").read_bytes()
    argv = train_argv(caches, run, "--resume")
    assert main(argv) == 1
    assert str(run / LAST) in error_line(capsys.readouterr().err)
    assert not marker.exists()
    assert (run / "log.jsonl").read_bytes() == before


def test_the_trainers_checkpoints_are_plain_data(trained):
    for name in (BEST, LAST):
        ckpt = torch.load(trained / name, weights_only=True)
        assert isinstance(ckpt["run"], dict) and ckpt["run"]["decoder"] == "pgp"
        assert all(
            isinstance(v, float) for h in ckpt["history"] for k, v in h.items() if k.startswith("val_")
        )


def test_plain_data_turns_objects_into_plain_values_and_refuses_the_rest():
    state = torch.nn.Linear(2, 2).state_dict()
    assert plain_data(state) is state  # nothing to change: the same dict, its _metadata kept
    plain = plain_data({"run": TINY, "best": np.float64(1.5), "steps": [np.int64(3)], "w": np.zeros(2)})
    assert plain["run"] == TINY.to_dict() and type(plain["best"]) is float and type(plain["steps"][0]) is int
    assert isinstance(plain["w"], torch.Tensor)
    with pytest.raises(CheckpointError, match=r"checkpoint\['history'\]\[0\] holds a object"):
        plain_data({"history": [object()]})


def test_an_old_pickled_checkpoint_converts_only_when_trusted(trained, tmp_path, capsys):
    run = copy_run(trained, tmp_path / "run")
    ckpt = torch.load(trained / BEST, weights_only=True)
    # as an older, pickling predzoo wrote it: the run config a dataclass, a numpy scalar
    old = {**ckpt, "run": RunConfig.from_dict(ckpt["run"]), "best_metric": np.float64(ckpt["best_metric"])}
    torch.save(old, run / BEST)
    with pytest.raises(CheckpointError, match="predzoo checkpoint convert"):
        load_checkpoint(run / BEST)

    converted = tmp_path / "converted.pt"
    assert main(["checkpoint", "convert", str(run / BEST), "--out", str(converted)]) == 1
    assert "--trust-pickle" in error_line(capsys.readouterr().err) and not converted.exists()
    assert main(["checkpoint", "convert", str(run / BEST), "--out", str(run / BEST), "--trust-pickle"]) == 0
    model, loaded = load_model(run)
    assert loaded["run"] == ckpt["run"] and type(loaded["best_metric"]) is float
    assert all(torch.equal(model.state_dict()[k], v) for k, v in ckpt["model"].items())


def test_convert_says_in_its_help_that_it_runs_the_files_code(capsys):
    with pytest.raises(SystemExit):
        main(["checkpoint", "convert", "--help"])
    assert "runs any code" in " ".join(capsys.readouterr().out.split())


# ------------------------------------------------------------------------------ weights of another model


def test_weights_of_another_model_are_one_line_naming_the_folder_and_the_difference(
    trained, caches, tmp_path, capsys
):
    ckpt = torch.load(trained / BEST, weights_only=True)
    run_config = RunConfig.from_dict(ckpt["run"])
    other = build_model(dataclasses.replace(run_config, decoder="mtp")).state_dict()
    reshaped = dict(ckpt["model"])
    name = next(iter(reshaped))
    reshaped[name] = torch.zeros(3, 1, 7)
    for label, weights, expected in (("other", other, "missing"), ("shape", reshaped, f"shape of {name}")):
        run = copy_run(trained, tmp_path / label)
        torch.save({**ckpt, "model": weights}, run / BEST)
        assert main(["evaluate", "--run", str(run), "--cache", str(caches[1])]) == 1
        line = error_line(capsys.readouterr().err)
        assert str(run) in line and expected in line


# ----------------------------------------------------------------------------------------- --out folders


def test_train_refuses_a_folder_that_is_not_a_run_and_touches_nothing(caches, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "log.jsonl").write_text("my own log\n")
    (out / "notes.txt").write_text("keep me")
    assert main(train_argv(caches, out)) == 1
    assert "not empty and holds no predzoo run" in error_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == ["log.jsonl", "notes.txt"]
    assert (out / "log.jsonl").read_text() == "my own log\n"


def test_train_refuses_a_run_of_another_config_and_resumes_its_own(caches, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train_argv(caches, out)) == 0
    log = (out / "log.jsonl").read_bytes()
    assert main(train_argv(caches, out, "--seed", "1")) == 1
    assert "belongs to another run" in error_line(capsys.readouterr().err)
    assert (out / "log.jsonl").read_bytes() == log
    json.loads((out / RUN_JSON).read_text())  # untouched, still the first run's
    assert main(train_argv(caches, out)) == 1
    assert "--resume" in error_line(capsys.readouterr().err)
    assert main(train_argv(caches, out, "--resume")) == 0


def test_run_refuses_a_foreign_run_folder_before_any_work(fixture_root, home, tmp_path, capsys):
    out = tmp_path / "runs"
    (out / "gat2-pgp-seed0").mkdir(parents=True)
    (out / "gat2-pgp-seed0" / "curves.png").write_bytes(b"someone else's figure")
    argv = [
        "run", "--dataroot", str(fixture_root), "--version", VERSION, "--splits", "mini_train,mini_val,mini_val",
        "--budget", "tiny", "--workers", "1", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 1
    assert "gat2-pgp-seed0" in error_line(capsys.readouterr().err)
    assert not home.exists(), "no cache may be built for a run that cannot start"
    assert (out / "gat2-pgp-seed0" / "curves.png").read_bytes() == b"someone else's figure"


# ------------------------------------------------------------------------------------------ NaN, inf


def test_non_finite_modes_are_misses_and_infinitely_far():
    gt = np.zeros((2, 12, 2))
    good = np.full((1, 12, 2), 0.5)
    traj = np.stack([np.full((2, 12, 2), np.nan), np.concatenate([np.full((1, 12, 2), np.inf), good])])
    probs = np.array([[0.6, 0.4], [0.6, 0.4]])
    out = displacement_metrics(traj, probs, gt)
    assert out["MissRate_2_1"].tolist() == [1.0, 1.0] and out["MissRate_2_5"].tolist() == [1.0, 0.0]
    assert out["minADE_1"].tolist() == [np.inf, np.inf]
    assert out["minADE_5"][0] == np.inf and out["minADE_5"][1] == pytest.approx(np.hypot(0.5, 0.5))
    assert out["minFDE_10"][1] == out["minADE_5"][1]
    # lanes: a non-finite final point reaches no lane (and the KD-tree never sees it)
    from scipy.spatial import cKDTree

    poses = np.array([[0.0, 0.0]])
    lanes = nearest_lanes(
        np.array([[np.nan, 0.0], [0.1, 0.0]]),
        np.array([0.0, 0.0]),
        cKDTree(poses),
        np.zeros(1),
        np.array([7]),
    )
    assert lanes.tolist() == [-1, 7]


@pytest.fixture
def nan_predictions(monkeypatch):
    """Every prediction's coordinates NaN (the training losses stay finite)."""
    real = Predictor.predict

    def predict(self, batch, generator=None):
        pred = real(self, batch, generator=generator)
        return dataclasses.replace(pred, traj=torch.full_like(pred.traj, float("nan")))

    monkeypatch.setattr(Predictor, "predict", predict)


def strict_json(text: str) -> dict:
    def refuse(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_evaluate_scores_nan_predictions_as_misses_with_the_maps_and_prints_valid_json(
    trained, caches, fixture_root, home, nan_predictions, capsys
):
    argv = ["evaluate", "--run", str(trained), "--cache", str(caches[1]), "--dataroot", str(fixture_root)]
    assert main([*argv, "--json"]) == 0
    captured = capsys.readouterr()
    metrics = strict_json(captured.out)
    assert metrics["MissRate_2_10"] == 1.0 and metrics["OffRoadRate"] == 1.0 and metrics["lanes_10"] == 0.0
    assert metrics["minADE_10"] is None and metrics["var_yaw_10"] is None and metrics["var_acc_10"] is None
    assert "not finite: minADE_1" in captured.err


def test_training_stops_when_validation_goes_non_finite(caches, tmp_path, nan_predictions, capsys):
    with pytest.raises(TrainingError, match="validation after epoch 0 gave minADE_1 = inf: decoder 'pgp'"):
        train(TINY, *caches, tmp_path / "api")
    assert not (tmp_path / "api" / BEST).exists() and not (tmp_path / "api" / LAST).exists()
    assert main(train_argv(caches, tmp_path / "cli")) == 1
    assert "epoch 0" in error_line(capsys.readouterr().err)


def test_training_stops_at_the_first_non_finite_loss_naming_epoch_step_and_term(
    caches, tmp_path, monkeypatch
):
    real = Predictor.loss

    def loss(self, batch, pred):
        terms = real(self, batch, pred)
        return {**terms, "total": terms["total"] * float("nan")}

    monkeypatch.setattr(Predictor, "loss", loss)
    with pytest.raises(
        TrainingError, match=r"epoch 0, step 0 \(pretrain\): loss term 'total' of decoder 'pgp'"
    ):
        train(TINY, *caches, tmp_path / "run")
    assert not (tmp_path / "run" / LAST).exists()


# ---------------------------------------------------------------------------------------- a full disk


def test_a_full_disk_leaves_no_temporary_and_names_the_path_and_free_space(
    caches, tmp_path, monkeypatch, capsys
):
    def full_disk(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"half a checkpoint")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(StorageError, match="No space left on device"):
        save_atomic({"x": 1}, tmp_path / LAST)
    assert list(tmp_path.iterdir()) == []

    out = tmp_path / "run"
    assert main(train_argv(caches, out)) == 1
    line = error_line(capsys.readouterr().err)
    assert str(out / BEST) in line and "No space left on device" in line and "free on its disk" in line
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


# ----------------------------------------------------------------------------- a run that cannot start


def test_train_on_a_corrupt_cache_creates_no_run_folder(caches, tmp_path, capsys):
    corrupt = tmp_path / "val"
    shutil.copytree(caches[1], corrupt)
    shard = next(corrupt.glob("shard-*.bin"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    out = tmp_path / "new-run"
    assert main(train_argv((caches[0], corrupt), out)) == 1
    assert "corrupt" in error_line(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize("resume", [False, True])
def test_ctrl_c_names_the_command_that_resumes(resume, caches, tmp_path, monkeypatch, capsys):
    import predzoo.training.trainer as trainer

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "train", interrupted)
    argv = train_argv(caches, tmp_path / "run", *(["--resume"] if resume else []))
    assert main(argv) == 130
    err = capsys.readouterr().err
    expected = shlex.join(["predzoo", *argv, *([] if resume else ["--resume"])])
    assert f"resume with: {expected}" in " ".join(err.split())


# ------------------------------------------------------------------------ what an independent review found


def test_the_convert_hint_is_offered_only_for_what_an_older_predzoo_pickled(
    trained, caches, tmp_path, capsys
):
    run = copy_run(trained, tmp_path / "run")
    write_hostile("torch_pickle_payload", run / BEST, tmp_path / "PAYLOAD_RAN", trained / BEST)
    assert main(["evaluate", "--run", str(run), "--cache", str(caches[1])]) == 1
    line = error_line(capsys.readouterr().err)
    assert "posix.system" in line and "do not convert it" in line and "--trust-pickle" not in line
    torch.save(
        {"model": {}, "run": RunConfig(encoder="gat2", decoder="pgp")}, run / BEST
    )  # what old ones held
    assert main(["evaluate", "--run", str(run), "--cache", str(caches[1])]) == 1
    assert "--trust-pickle" in error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    ("field", "value"),
    [("epoch", None), ("history", None), ("optimizer", {"state": 1}), ("epoch", "x"), ("best_metric", "x")],
)
def test_resume_from_a_plain_checkpoint_with_a_damaged_training_state_is_one_line(
    field, value, trained, caches, tmp_path, capsys
):
    run = copy_run(trained, tmp_path / "run")
    ckpt = torch.load(run / LAST, weights_only=True)
    if value is None:
        del ckpt[field]
    else:
        ckpt[field] = value
    torch.save(ckpt, run / LAST)
    assert main(train_argv(caches, run, "--resume")) == 1
    assert "cannot be resumed from" in error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    "run_config", [{"decoder_options": "x"}, {"future_steps": -5}, {"encoder": ["gat2"]}]
)
def test_a_plain_checkpoint_with_a_damaged_run_config_is_one_line(
    run_config, trained, caches, tmp_path, capsys
):
    run = copy_run(trained, tmp_path / "run")
    ckpt = torch.load(run / BEST, weights_only=True)
    ckpt["run"] = {**ckpt["run"], **run_config}
    torch.save(ckpt, run / BEST)
    assert main(["evaluate", "--run", str(run), "--cache", str(caches[1])]) == 1
    assert str(run / BEST) in error_line(capsys.readouterr().err)


def test_training_never_writes_through_a_link_planted_at_a_name_of_its_own(trained, caches, tmp_path, capsys):
    run = copy_run(trained, tmp_path / "run")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (run / ".last.pt.tmp").symlink_to(victim)
    assert main(train_argv(caches, run, "--resume")) == 1
    assert "symbolic link" in error_line(capsys.readouterr().err)
    assert victim.read_text() == "precious"


def test_a_submission_of_non_finite_predictions_is_refused_and_nothing_is_written(
    trained, caches, nan_predictions, tmp_path, capsys
):
    out = tmp_path / "sub.json"
    assert main(["submit", "--run", str(trained), "--cache", str(caches[1]), "--out", str(out)]) == 1
    assert "not finite" in error_line(capsys.readouterr().err)
    assert not out.exists() and not list(tmp_path.glob(".sub.json.*"))


def test_ctrl_c_of_a_command_that_does_not_resume_says_no_resume(trained, caches, monkeypatch, capsys):
    import predzoo.checkpoints as checkpoints

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoints, "load_model", interrupted)
    argv = ["evaluate", "--run", str(trained), "--cache", str(caches[1])]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "resume with" not in err


def test_run_of_several_seeds_refuses_to_overwrite_a_foreign_summary(fixture_root, home, tmp_path, capsys):
    out = tmp_path / "runs"
    out.mkdir()
    (out / "metrics.md").write_text("my own table")
    argv = [
        "run", "--dataroot", str(fixture_root), "--version", VERSION, "--splits", "mini_train,mini_val,mini_val",
        "--budget", "tiny", "--workers", "1", "--seeds", "2", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 1
    assert "metrics.md" in error_line(capsys.readouterr().err)
    assert not home.exists() and (out / "metrics.md").read_text() == "my own table"
