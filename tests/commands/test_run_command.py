"""``predzoo run`` end to end on the fixture: caches, training, evaluation, report, seeds, resume."""

from __future__ import annotations

import json

import pytest

from predzoo.cli import main
from predzoo.errors import PredzooError

pytestmark = pytest.mark.slow  # every test here simulates or trains end to end


@pytest.fixture(scope="module")
def finished(fixture_root, tmp_path_factory):
    home = tmp_path_factory.mktemp("home")
    out = tmp_path_factory.mktemp("runs")
    mp = pytest.MonkeyPatch()
    mp.setenv("PREDZOO_HOME", str(home))
    argv = [
        "run", "--dataroot", str(fixture_root), "--version", "v1.0-mini",
        "--splits", "mini_train,mini_val,mini_val", "--budget", "tiny", "--num-samples", "30",
        "--pretrain-epochs", "1", "--finetune-epochs", "1", "--seeds", "2", "--workers", "1", "--out", str(out),
    ]  # fmt: skip
    code = main(argv)
    yield code, out, argv
    mp.undo()


def test_run_trains_evaluates_and_reports_every_seed(finished):
    code, out, _ = finished
    assert code == 0
    for seed in (0, 1):
        run = out / f"gat2-pgp-seed{seed}"
        report = json.loads((run / "metrics.json").read_text())
        assert report["run"]["seed"] == seed and report["samples"] > 0
        for key in ("minADE_10", "MissRate_2_10", "OffRoadRate", "lanes_10", "var_speed_10"):
            assert key in report["metrics"] and key in report["constant_velocity"]
        assert len(list((run / "plots").glob("sample-*.png"))) >= 1
    table = (out / "metrics.md").read_text()
    assert "gat2 + pgp" in table and "constant velocity" in table and "±" in table  # mean ± std over seeds
    seeds = json.loads((out / "gat2-pgp-seeds.json").read_text())
    assert len(seeds) == 2 and seeds[0] != seeds[1]


def test_a_finished_run_is_not_overwritten_and_resume_reuses_it(finished, capsys):
    _, out, argv = finished
    assert main(argv) == 1
    assert "already holds a finished run" in capsys.readouterr().err
    before = (out / "gat2-pgp-seed0" / "last.pt").stat().st_mtime_ns
    assert main([*argv, "--resume"]) == 0
    assert (out / "gat2-pgp-seed0" / "last.pt").stat().st_mtime_ns == before, "resume must not retrain"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--encoder", "nope"], "unknown encoder preset 'nope' (known: gat1, gat2"),
        (["--decoder", "pgpp"], "did you mean 'pgp'?"),
        (
            ["--budget", "quik"],
            "unknown budget 'quik' (known: full, paper, quick, short, standard, tiny); did you mean 'quick'?",
        ),
        (["--preset", "ful"], "unknown SUMO-town preset 'ful'"),
        (["--device", "cuda:7"], "device 'cuda:7'"),
        (["--device", "gpu"], "unknown device 'gpu'"),
        (["--seeds", "0"], "--seeds must be at least 1"),
    ],
)
def test_a_bad_name_stops_before_any_work_in_one_line(args, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PREDZOO_HOME", str(tmp_path / "data"))
    assert main(["run", *args]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []  # no simulation, no cache, no run folder


def test_debug_shows_the_traceback(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(PredzooError, match="unknown encoder preset"):
        main(["--debug", "run", "--encoder", "nope"])


def test_run_trains_the_short_budget_by_default_the_short_leaderboards_gat2_pgp(tmp_path):
    """The main job's default is the leaderboard's schedule at half its epochs, and exactly the
    configuration the short leaderboard trains for gat2 + pgp (so the README may quote its seeds for it)."""
    from predzoo.checkpoints import with_cache_horizon
    from predzoo.cli import build_parser
    from predzoo.commands.run import run_config_from_args
    from predzoo.leaderboard.plan import DataSpec, build_plan

    args = build_parser().parse_args(["run", "--encoder", "gat2", "--decoder", "pgp"])
    assert args.budget == "short"
    mine = with_cache_horizon(run_config_from_args(args), 12)
    data = DataSpec(str(tmp_path), "v1.0-trainval", "train", "train_val", "val", "quick")
    plan = build_plan(data, tables=["encoder"], budget="short", seeds=3)
    (theirs,) = [r for r in plan.runs if (r.encoder, r.decoder, r.seed) == ("gat2", "pgp", 0)]
    assert mine.digest() == theirs.digest
    assert (mine.pretrain_epochs, mine.finetune_epochs, mine.lr_schedule) == (8, 22, "cosine")
