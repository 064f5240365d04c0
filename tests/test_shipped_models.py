"""The shipped models: listed, loaded by name, their cards' figures those of their runs, a re-score on
the check split that catches any moved number, fine-tuning from one, and one line for a wrong name."""

from __future__ import annotations

import json
import re
import shutil
import tomllib
import warnings
from pathlib import Path

import pytest
import torch

import predzoo
from predzoo.checkpoints import build_model, load_checkpoint
from predzoo.cli import main
from predzoo.data.batch import collate
from predzoo.data.dataset import CacheDataset
from predzoo.errors import CheckpointError, PredzooError
from predzoo.leaderboard import zoo_check
from predzoo.leaderboard.ship import median_seed
from predzoo.leaderboard.zoo_check import (
    CHECK_TOLERANCE,
    CheckSplit,
    check_split,
    metric_changes,
    recheck,
)
from predzoo.run_config import RunConfig
from predzoo.training.trainer import init_weights
from predzoo.zoo import INDEX, load_shipped, read_zoo, resolve_weights, shipped

ROOT = Path(__file__).resolve().parents[1]
ZOO = read_zoo()
pytestmark = pytest.mark.skipif(not ZOO.models, reason="this checkout ships no models")


def error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    return lines[0]


def card_rows(text: str, heading: str) -> dict[str, list[str]]:
    """The rows of the first Markdown table after ``heading``: first cell → the other cells."""
    part = text.split(heading, 1)[1]
    rows = {}
    for line in part.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
        elif rows and not line.startswith("|"):
            break
    return rows


def test_every_shipped_model_is_listed_and_its_card_shows_its_run_s_metrics(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    source = ROOT / ZOO.source["leaderboard"]
    for m in ZOO.models:
        assert m.name in out
        run = json.loads((source / "runs" / m.facts["from_run"] / "metrics.json").read_text())
        assert m.metrics == run["metrics"]
        assert m.run == run["run"] and m.seed == run["run"]["seed"] and m.best_epoch == run["best_epoch"]
        rows = card_rows(m.card_text(), "## Metrics on")
        for name, value in run["metrics"].items():
            assert rows[name][0] == f"{value:.3f}", (m.name, name)
            assert rows[name][1].startswith(f"{m.row_mean[name]:.3f}")
        assert f"--seed {m.seed}" in m.card_text() and f"--encoder {m.encoder}" in m.card_text()
    assert main(["models", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [e["name"] for e in listed] == ZOO.names()


def test_the_shipped_seed_is_the_row_s_median_and_the_row_mean_is_its_seeds(capsys):
    source = ROOT / ZOO.source["leaderboard"]
    runs = json.loads((source / "runs.json").read_text())["runs"]
    for m in ZOO.models:
        mine = [r for r in runs if (r["encoder"], r["decoder"]) == (m.encoder, m.decoder) and r["metrics"]]
        assert m.seed == median_seed({r["seed"]: r["metrics"]["minADE_10"] for r in mine})
        mean = sum(r["metrics"]["minADE_10"] for r in mine) / len(mine)
        assert m.row_mean["minADE_10"] == pytest.approx(mean, rel=1e-12)


def test_each_model_carries_the_paper_s_values_of_every_row_it_stands_for():
    """A model stands for rows of several tables (Table 3's errors, Table 5's variances): its card's
    paper column has them all, from the registry the leaderboard was planned with."""
    tables = tomllib.loads((ROOT / ZOO.source["leaderboard"] / "registry.toml").read_text())["leaderboard"]
    for m in ZOO.models:
        expected: dict[str, float] = {}
        for table in tables.values():
            for row in table.get("rows", []):
                if (row["encoder"], row["decoder"]) == (m.encoder, m.decoder):
                    expected.update(row.get("paper", {}))
        assert m.facts["paper"] == expected, m.name


def test_a_shipped_model_loads_by_name_and_predicts(fixture_caches):
    name = ZOO.models[0].name
    model = predzoo.from_pretrained(name)
    assert not model.training
    ckpt = load_checkpoint(shipped(name).weights_path)
    assert "optimizer" not in ckpt
    for key, value in model.state_dict().items():
        assert torch.equal(value, ckpt["model"][key]), key
    batch = collate([CacheDataset(fixture_caches[1])[i] for i in range(2)])
    pred = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert pred.traj.shape[:2] == pred.probs.shape and torch.isfinite(pred.traj).all()


def test_evaluate_takes_a_shipped_model_by_name(fixture_caches, capsys):
    name = ZOO.models[0].name
    opts = ["--decoder-option", "eval_samples=50"]
    assert main(["evaluate", "--model", name, "--cache", str(fixture_caches[1]), "--json", *opts]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert 0 < metrics["minADE_10"] < 100


def test_submit_and_show_take_a_shipped_model_by_name(fixture_caches, tmp_path):
    name, val = ZOO.models[0].name, str(fixture_caches[1])
    opts = ["--decoder-option", "eval_samples=50"]
    out = tmp_path / "submission.json"
    assert main(["submit", "--model", name, "--cache", val, "--out", str(out), *opts]) == 0
    assert len(json.loads(out.read_text())) == len(CacheDataset(fixture_caches[1]))
    assert (
        main(["show", "--model", name, "--cache", val, "--index", "0", "--out", str(tmp_path / "png"), *opts])
        == 0
    )
    assert (tmp_path / "png" / "sample-0.png").stat().st_size > 0


def test_a_wrong_name_is_one_line_with_the_known_names_and_a_did_you_mean(fixture_caches, capsys, tmp_path):
    name = ZOO.models[0].name
    typo = name[:-1]
    assert main(["evaluate", "--model", typo, "--cache", str(fixture_caches[1])]) == 1
    line = error_line(capsys.readouterr().err)
    assert f"no shipped model named '{typo}'; did you mean '{name}'?" in line
    assert all(n in line for n in ZOO.names())
    assert main(["models", "card", typo]) == 1
    assert "did you mean" in error_line(capsys.readouterr().err)
    out = tmp_path / "run"
    train = ["train", "--budget", "tiny", "--train-cache", str(fixture_caches[0])]
    train += ["--val-cache", str(fixture_caches[1]), "--out", str(out), "--init-from", typo]
    assert main(train) == 1
    assert f"did you mean '{name}'?" in error_line(capsys.readouterr().err)
    assert not out.exists()


@pytest.fixture
def zoo_copy(tmp_path) -> Path:
    folder = tmp_path / "zoo"
    shutil.copytree(ZOO.folder, folder, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    return folder


def _edit_index(folder: Path, edit) -> None:
    index = json.loads((folder / INDEX).read_text())
    edit(index["models"][0])
    (folder / INDEX).write_text(json.dumps(index))


def test_a_shipped_model_that_no_longer_matches_the_code_fails_naming_it_and_what_changed(zoo_copy):
    name = ZOO.models[0].name

    def wider(entry):  # what a change of the encoder's default width would do to the rebuilt model
        entry["architecture"]["encoder"]["hidden_dim"] = 48

    _edit_index(zoo_copy, wider)
    with pytest.raises(CheckpointError, match=rf"^shipped model {name} no longer matches .*shape of ") as exc:
        load_shipped(name, zoo_copy)
    assert "\n" not in str(exc.value)

    def renamed(entry):  # a config field this predzoo does not have (one removed or renamed since)
        entry["architecture"]["encoder"].pop("hidden_dim")
        entry["architecture"]["encoder"]["hidden_size"] = 32

    _edit_index(zoo_copy, renamed)
    with pytest.raises(PredzooError, match=rf"shipped model {name}: encoder: unknown key 'hidden_size'"):
        load_shipped(name, zoo_copy)


def test_a_record_this_predzoo_cannot_build_or_that_is_not_its_weights_fails_naming_the_model(zoo_copy):
    name = ZOO.models[0].name

    def removed_layer(entry):  # a graph layer plugin that is no longer installed
        entry["architecture"]["encoder"]["graph_layer"] = "gat3"

    _edit_index(zoo_copy, removed_layer)
    with pytest.raises(CheckpointError, match=rf"^shipped model {name}: encoder: unknown graph layer 'gat3'"):
        load_shipped(name, zoo_copy)
    shutil.copy(ZOO.folder / INDEX, zoo_copy / INDEX)

    def other_run(entry):  # the index describes another training run than the weights'
        entry["run"]["seed"] += 1

    _edit_index(zoo_copy, other_run)
    with pytest.raises(
        CheckpointError, match=rf"^shipped model {name}: .* was not trained with the run config"
    ):
        load_shipped(name, zoo_copy)


def test_a_config_field_added_since_shipping_is_said_not_silently_defaulted(zoo_copy):
    name = ZOO.models[0].name
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every field recorded: no warning
        load_shipped(name, zoo_copy)

    def older(entry):  # what an index written before the field existed looks like
        entry["architecture"]["encoder"].pop("hidden_dim")
        entry["architecture"]["decoder_config"].pop("lane_filter_min_keep")

    _edit_index(zoo_copy, older)
    with pytest.warns(
        UserWarning,
        match=rf"shipped model {name} records no encoder.hidden_dim, decoder.lane_filter_min_keep",
    ):
        load_shipped(name, zoo_copy)


def test_a_misspelt_decoder_option_blames_the_option_not_the_model():
    name = ZOO.models[0].name
    with pytest.raises(
        PredzooError, match=r"unknown decoder option 'eval_sample'.*did you mean 'eval_samples'"
    ) as exc:
        predzoo.from_pretrained(name, eval_sample=50)
    assert not isinstance(exc.value, CheckpointError)


def test_a_damaged_installed_zoo_does_not_block_init_from_a_path(zoo_copy, monkeypatch):
    from predzoo import zoo as zoo_module

    def damaged(folder=None):
        raise PredzooError("models.json cannot be read")

    monkeypatch.setattr(zoo_module, "read_zoo", damaged)
    path = zoo_copy / ZOO.models[0].weights
    assert resolve_weights(str(path))[1:] == (str(path), ZOO.models[0].sha256)
    with pytest.raises(PredzooError, match="cannot be read"):
        resolve_weights(ZOO.models[0].name)  # a name needs the index


def test_an_index_cannot_point_outside_its_folder(zoo_copy):
    name = ZOO.models[0].name

    def escaping(entry):
        entry["weights"] = f"../{name}.pt"

    _edit_index(zoo_copy, escaping)
    with pytest.raises(PredzooError, match=re.escape(f"the files of {name} are not weights/{name}.pt")):
        read_zoo(zoo_copy)

    def pathlike(entry):
        entry["name"] = "../evil"

    _edit_index(zoo_copy, pathlike)
    with pytest.raises(PredzooError, match=re.escape("'../evil' is not a model name")):
        read_zoo(zoo_copy)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda index: index.update(models=None), "its models must be a list"),
        (lambda index: index["models"].append(index["models"][0]), "twice"),
        (
            lambda index: index["models"][0]["metrics"].update(minADE_10="1.1"),
            "are not metric names and numbers",
        ),
        (lambda index: index["models"][0].pop("sha256"), "is damaged"),
    ],
)
def test_a_damaged_index_is_one_line(zoo_copy, damage, message, capsys):
    index = json.loads((zoo_copy / INDEX).read_text())
    damage(index)
    (zoo_copy / INDEX).write_text(json.dumps(index))
    assert main(["models", "--zoo", str(zoo_copy)]) == 1
    assert message in error_line(capsys.readouterr().err)


def test_a_zoo_folder_that_is_not_there_is_an_error_not_an_empty_list(tmp_path, capsys):
    assert main(["models", "--zoo", str(tmp_path / "nowhere")]) == 1
    assert "no zoo folder at" in error_line(capsys.readouterr().err)


def test_init_from_prefers_the_shipped_name_and_a_run_never_starts_on_a_bad_one(
    tmp_path, monkeypatch, capsys
):
    name = ZOO.models[0].name
    monkeypatch.chdir(tmp_path)
    (tmp_path / name).mkdir()  # a folder named like the model: the name still means the shipped model
    assert resolve_weights(name)[1:] == (f"shipped model {name}", ZOO.models[0].sha256)
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        resolve_weights(f"./{name}")
    monkeypatch.setenv("PREDZOO_HOME", str(tmp_path / "home"))
    assert main(["run", "--init-from", name[:-1], "--out", str(tmp_path / "runs")]) == 1
    assert "did you mean" in error_line(capsys.readouterr().err)
    assert not (tmp_path / "home").exists() and not (tmp_path / "runs").exists()  # nothing simulated


def test_damaged_weights_are_refused_by_their_digest(zoo_copy):
    entry = read_zoo(zoo_copy).models[0]
    path = zoo_copy / entry.weights
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match its SHA-256"):
        load_shipped(entry.name, zoo_copy)


def test_metric_changes_name_each_metric_and_both_values():
    stored = {"minADE_10": 1.0, "OffRoadRate": 0.05, "lanes_10": None}
    now = {**stored, "lanes_10": 2.0}
    assert metric_changes(stored, {**now, "minADE_10": 1.0 + CHECK_TOLERANCE / 2}) == [
        "lanes_10: stored None, now 2.0"
    ]
    moved = metric_changes({**stored, "lanes_10": 2.0}, {**now, "minADE_10": 1.00001, "OffRoadRate": 0.06})
    assert moved[0].startswith("OffRoadRate: stored 0.05, now 0.06 (moved +0.01)")
    assert moved[1].startswith("minADE_10: stored 1.0, now 1.00001 (moved +1e-05)") and len(moved) == 2
    assert metric_changes(stored, {"minADE_10": 1.0, "OffRoadRate": 0.05}) == [
        "lanes_10: stored None, now 'absent' (not a finite number)"
    ]
    # a NaN (None in JSON) never passes, not even where the stored value was NaN too
    assert metric_changes(stored, stored) == ["lanes_10: stored None, now None (not a finite number)"]
    assert metric_changes({"a": 1.0}, {"a": float("nan")}) == ["a: stored 1.0, now nan (not a finite number)"]


def test_the_check_compares_at_the_code_s_tolerance_whatever_the_index_says(zoo_copy, monkeypatch):
    index = json.loads((zoo_copy / INDEX).read_text())
    index["check"]["tolerance"] = 1.0  # an edited index cannot loosen the check
    (zoo_copy / INDEX).write_text(json.dumps(index))
    entry = read_zoo(zoo_copy).get(ZOO.check["model"])
    moved = {**entry.check_metrics, "minADE_10": entry.check_metrics["minADE_10"] + 10 * CHECK_TOLERANCE}
    monkeypatch.setattr(zoo_check, "check_metrics", lambda model, seed, check: moved)
    split = CheckSplit(None, Path("unused"), dict(ZOO.check))  # type: ignore[arg-type]
    changes = recheck(entry.name, split, zoo_copy)
    assert len(changes) == 1 and changes[0].startswith("minADE_10: stored")


@pytest.mark.slow
def test_the_ci_model_re_scored_on_the_check_split_gives_its_stored_values(sumo_tiny, monkeypatch, tmp_path):
    """Data preparation, the lane graph, the encoder, the decoder and the metrics: a change to any of
    them that moves a number fails here, naming the metric and both values."""
    monkeypatch.setenv("PREDZOO_HOME", str(tmp_path / "home"))
    split = check_split(workers=1, dataroot=sumo_tiny)
    assert split.description["tokens_digest"] == ZOO.check["tokens_digest"]
    assert recheck(ZOO.check["model"], split) == []


def test_fine_tuning_starts_from_the_shipped_weights_after_checking_shapes(fixture_caches, tmp_path, capsys):
    m = ZOO.models[0]
    run = RunConfig(encoder=m.encoder, decoder=m.decoder, init_from=m.name)
    model = build_model(run)
    init_weights(model, run)
    for key, value in model.state_dict().items():
        assert torch.equal(value, load_checkpoint(m.weights_path)["model"][key]), key
    assert RunConfig(encoder=m.encoder, decoder=m.decoder).digest() != run.digest()

    out = tmp_path / "tuned"
    train = ["train", "--budget", "tiny", "--pretrain-epochs", "0", "--finetune-epochs", "1"]
    train += ["--num-samples", "20", "--train-cache", str(fixture_caches[0])]
    train += ["--val-cache", str(fixture_caches[1]), "--encoder", m.encoder]
    assert main([*train, "--decoder", m.decoder, "--out", str(out), "--init-from", m.name]) == 0
    stored = json.loads((out / "run.json").read_text())["run"]
    assert stored["init_from"] == m.name and stored["init_digest"] == m.sha256
    capsys.readouterr()

    other = "mtp" if m.decoder != "mtp" else "pgp"
    assert main([*train, "--decoder", other, "--out", str(tmp_path / "other"), "--init-from", m.name]) == 1
    line = error_line(capsys.readouterr().err)
    assert re.search(
        rf"--init-from {m.name}: the weights of shipped model {m.name} do not fit .*missing", line
    )
    assert not (tmp_path / "other").exists()
