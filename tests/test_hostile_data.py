"""Hostile and broken inputs to ``data prepare``, cache manifests and plugins: each is one line, and
nothing predzoo did not make is touched."""

from __future__ import annotations

import errno
import fcntl
import importlib
import json
import multiprocessing as mp
import os
import shutil
import signal
import textwrap
import threading
import warnings
from pathlib import Path

import pytest

from predzoo.cli import main
from predzoo.data.cache import prepare
from predzoo.data.cache_folder import MARKER
from predzoo.data.dataset import CacheDataset
from predzoo.data.manifest import MANIFEST, cache_dataset, read_manifest
from predzoo.errors import CacheError, DatarootError, PluginError, StorageError
from predzoo.registry import (
    catalog,
    get_decoder,
    get_decoder_cls,
    get_plugin_manager,
    list_decoders,
    load_presets,
    reset_plugin_manager,
)
from predzoo.registry.plugin_manager import PluginWarning
from predzoo.synth import fixture as fx

SPLIT = "mini_train"


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text, text
    return text


def temporaries(out: Path) -> list[str]:
    return sorted(p.name for p in out.glob(".*.tmp*"))


def shard_digests(out: Path) -> dict[str, str]:
    manifest = json.loads((out / MANIFEST).read_text())
    return {name: entry["digest"] for name, entry in manifest["shards"].items()}


@pytest.fixture
def broken_root(fixture_root, tmp_path):
    """A private copy of the fixture dataroot, to damage."""
    root = tmp_path / "nuscenes"
    shutil.copytree(fixture_root, root)
    return root


def open_adapter(root: Path):
    from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter

    return NuScenesAdapter(root, fx.VERSION)


# --- a folder predzoo did not make is never written ------------------------------------------------


@pytest.mark.parametrize(
    "files",
    [
        {MANIFEST: '{"title": "my thesis"}', "shard-00000.bin": "chapter one"},
        {"shard-00000.bin": "chapter one", "notes.txt": "keep me"},
        {MANIFEST: "[]"},
    ],
)
def test_prepare_refuses_a_folder_it_did_not_make_and_touches_nothing(tmp_path, adapter, files):
    out = tmp_path / "theirs"
    out.mkdir()
    for name, text in files.items():
        (out / name).write_text(text)
    with pytest.raises(CacheError) as info:
        prepare(adapter, SPLIT, out, shard_size=32)
    assert "refusing" in one_line(info) and str(out) in str(info.value)
    assert sorted(p.name for p in out.iterdir()) == sorted(files)
    assert all((out / name).read_text() == text for name, text in files.items())


def test_cli_refuses_a_foreign_out_in_one_line(tmp_path, fixture_root, capsys):
    out = tmp_path / "theirs"
    out.mkdir()
    (out / "shard-00000.bin").write_text("not ours")
    args = ["data", "prepare", "--dataroot", str(fixture_root), "--version", fx.VERSION]
    assert main([*args, "--split", "mini_val", "--out", str(out), "--workers", "1"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a predzoo cache" in err
    assert (out / "shard-00000.bin").read_text() == "not ours"


def test_an_empty_folder_is_taken_and_marked(tmp_path, adapter):
    out = tmp_path / "empty"
    out.mkdir()
    summary = prepare(adapter, SPLIT, out, shard_size=32)
    assert (out / MARKER).is_file() and summary.shards_built > 0
    assert prepare(adapter, SPLIT, out, shard_size=32).shards_built == 0


def test_a_cache_made_before_the_marker_is_reused_with_the_same_key_and_digests(tmp_path, adapter):
    out = tmp_path / "old"
    prepare(adapter, SPLIT, out, shard_size=32, limit=40)
    (out / MARKER).unlink()  # as predzoo wrote caches before it marked them
    before = json.loads((out / MANIFEST).read_text())
    again = prepare(adapter, SPLIT, out, shard_size=32, limit=40)
    after = json.loads((out / MANIFEST).read_text())
    assert again.shards_built == 0 and again.shards_reused == 2
    assert after["key"] == before["key"] and after["shards"] == before["shards"]
    assert (out / MARKER).is_file()
    # and one interrupted before the marker is resumed
    (out / MARKER).unlink()
    (out / "shard-00001.bin").unlink()
    resumed = prepare(adapter, SPLIT, out, shard_size=32, limit=40)
    assert (resumed.shards_reused, resumed.shards_built) == (1, 1)
    assert shard_digests(out) == {k: v["digest"] for k, v in before["shards"].items()}


# --- a full disk ---------------------------------------------------------------------------------------


def test_a_full_disk_leaves_no_temporary_names_the_path_and_the_rerun_succeeds(
    tmp_path, adapter, monkeypatch
):
    out = tmp_path / "c"
    real_fsync = os.fsync
    calls = []

    def full_on_the_second_shard(fd: int) -> None:
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full_on_the_second_shard)
    with pytest.raises(StorageError) as info:
        prepare(adapter, SPLIT, out, shard_size=32)
    message = one_line(info)
    assert "shard-00001.bin" in message and "free" in message
    assert temporaries(out) == []
    monkeypatch.setattr(os, "fsync", real_fsync)  # space freed
    rerun = prepare(adapter, SPLIT, out, shard_size=32)
    assert rerun.shards_reused == 1 and rerun.shards_built == 2
    assert temporaries(out) == [] and len(CacheDataset(out)) == rerun.written


def test_a_full_disk_while_writing_the_manifest_leaves_no_temporary(tmp_path, adapter, monkeypatch):
    out = tmp_path / "c"

    def full(path: Path, text: str, *args, **kwargs) -> None:
        with open(path, "w") as fh:
            fh.write(text[: len(text) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(StorageError) as info:
        prepare(adapter, SPLIT, out, shard_size=32)
    assert MANIFEST in one_line(info) and "free" in str(info.value)
    assert temporaries(out) == []


# --- two prepares on one folder ----------------------------------------------------------------------


def test_a_second_prepare_waits_for_the_first_and_writes_nothing_meanwhile(tmp_path, adapter):
    out = tmp_path / "c"
    out.mkdir()
    holder = os.open(out / MARKER, os.O_RDWR | os.O_CREAT)
    fcntl.flock(holder, fcntl.LOCK_EX)
    waiting = threading.Event()
    messages: list[str] = []
    result: dict = {}

    def second() -> None:
        try:
            result["summary"] = prepare(
                adapter,
                SPLIT,
                out,
                shard_size=32,
                on_wait=lambda text: (messages.append(text), waiting.set()),
            )
        except BaseException as exc:  # reported by the assertions below
            result["error"] = exc
            waiting.set()

    thread = threading.Thread(target=second)
    thread.start()
    try:
        assert waiting.wait(30), "the second prepare did not wait"
        assert "error" not in result and "another prepare" in messages[0]
        assert sorted(p.name for p in out.iterdir()) == [MARKER]
    finally:
        os.close(holder)
        thread.join(60)
    assert "error" not in result, result.get("error")
    assert result["summary"].shards_built == 3 and len(CacheDataset(out)) == result["summary"].written


def _prepare_in_child(root: str, out: str) -> None:
    prepare(open_adapter(Path(root)), SPLIT, out, shard_size=32)


def test_two_prepare_processes_on_one_folder_both_succeed(tmp_path, fixture_root):
    out = tmp_path / "c"
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_prepare_in_child, args=(str(fixture_root), str(out))) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert temporaries(out) == [] and len(CacheDataset(out)) == 85


# --- one NaN pose ---------------------------------------------------------------------------------------


def test_one_nan_pose_masks_that_agent_only_and_names_what_it_drops(broken_root, adapter, tmp_path):
    tokens = fx.fixture_tokens()
    scene = fx.SCENE_SPLITS[SPLIT]
    instance, bad_sample = tokens.instances[(scene, "braker")], tokens.samples[scene][5]
    table = broken_root / fx.VERSION / "sample_annotation.json"
    anns = json.loads(table.read_text())
    hit = next(a for a in anns if a["instance_token"] == instance and a["sample_token"] == bad_sample)
    hit["translation"][1] = float("nan")
    table.write_text(json.dumps(anns))

    summary = prepare(open_adapter(broken_root), SPLIT, tmp_path / "c", shard_size=32)
    assert "invalid" not in summary.skipped
    # only the braker's own targets whose future or present holds the bad pose are dropped
    reaching_the_bad_pose = {f"{instance}_{s}" for s in tokens.samples[scene][:6]}
    written = [s.token for s in CacheDataset(tmp_path / "c")]
    assert set(adapter.split_tokens(SPLIT)) - set(written) <= reaching_the_bad_pose
    assert summary.written >= 85 - len(reaching_the_bad_pose)
    assert summary.notes["agent_poses_masked_non_finite"] > 0
    for reason, example in summary.skip_examples.items():
        assert example.startswith(instance), (reason, example)

    later = f"{instance}_{tokens.samples[scene][7]}"  # the bad pose is two steps back in its history
    sample = CacheDataset(tmp_path / "c")[written.index(later)]
    assert sample.target_hist_mask.tolist() == [True, True, False, True, True]
    prepare(adapter, SPLIT, tmp_path / "clean", shard_size=32)
    clean = CacheDataset(tmp_path / "clean")
    assert sample.num_agents == next(s for s in clean if s.token == later).num_agents


def test_a_skipped_target_is_shown_with_its_token_by_the_cli(broken_root, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")
    table = broken_root / fx.VERSION / "sample_annotation.json"
    anns = json.loads(table.read_text())
    tokens = fx.fixture_tokens()
    scene = fx.SCENE_SPLITS["mini_val"]
    instance, sample = tokens.instances[(scene, "left_turner")], tokens.samples[scene][3]
    hit = next(a for a in anns if a["instance_token"] == instance and a["sample_token"] == sample)
    hit["translation"][0] = float("inf")
    table.write_text(json.dumps(anns))
    args = ["data", "prepare", "--dataroot", str(broken_root), "--version", fx.VERSION, "--split", "mini_val"]
    assert main([*args, "--out", str(tmp_path / "c"), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "skipped: non_finite_pose" in out and f"{instance}_{sample}" in out


# --- manifests that are not predzoo's -----------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        "[]",
        "3",
        '{"key": {}}',
        '{"key": {}, "shards": [], "config": {}}',
        '{"key": {}, "shards": {"shard-00000.bin": {"bytes": 1}}, "config": {}, "complete": true}',
        '{"key": [], "shards": {}, "config": {}}',
    ],
)
def test_a_manifest_that_is_not_predzoos_is_one_line_wherever_it_is_read(tmp_path, text):
    out = tmp_path / "c"
    out.mkdir()
    (out / MANIFEST).write_text(text)
    for read in (read_manifest, cache_dataset, CacheDataset):
        with pytest.raises(CacheError) as info:
            read(out)
        assert str(out / MANIFEST) in one_line(info)


def test_a_manifest_with_a_foreign_config_is_one_line(tmp_path, adapter):
    out = tmp_path / "c"
    prepare(adapter, SPLIT, out, shard_size=32, limit=10)
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["config"] = {"no_such_field": 1}
    (out / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(CacheError) as info:
        CacheDataset(out)
    assert str(out / MANIFEST) in one_line(info)


def test_prepare_over_its_own_folder_with_a_damaged_manifest_is_one_line(tmp_path, adapter):
    out = tmp_path / "c"
    prepare(adapter, SPLIT, out, shard_size=32, limit=10)
    (out / MANIFEST).write_text("[]")
    with pytest.raises(CacheError) as info:
        prepare(adapter, SPLIT, out, shard_size=32, limit=10)
    assert str(out / MANIFEST) in one_line(info)


# --- a run that cannot start creates nothing ------------------------------------------------------------


def test_prepare_with_a_missing_map_creates_nothing(broken_root, tmp_path):
    (broken_root / "maps" / "expansion" / f"{fx.MAP_NAME}.json").unlink()
    adapter = open_adapter(broken_root)
    fresh = tmp_path / "fresh" / "c"
    with pytest.raises(DatarootError, match="map expansion file"):
        prepare(adapter, SPLIT, fresh, shard_size=32)
    assert not fresh.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatarootError, match="map expansion file"):
        prepare(adapter, SPLIT, empty, shard_size=32)
    assert list(empty.iterdir()) == []


def test_a_missing_map_leaves_a_finished_cache_as_it_was(broken_root, tmp_path, adapter):
    out = tmp_path / "c"
    prepare(adapter, SPLIT, out, shard_size=32, limit=40)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.name != MARKER}
    (broken_root / "maps" / "expansion" / f"{fx.MAP_NAME}.json").unlink()
    # another dataroot: another key, so every shard would be rebuilt, but the map is missing
    with pytest.raises(DatarootError, match="map expansion file"):
        prepare(open_adapter(broken_root), SPLIT, out, shard_size=32, limit=40)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != MARKER} == before


# --- plugins ---------------------------------------------------------------------------------------------


def fake_distribution(site: Path, name: str, entry_points: dict[str, str], modules: dict[str, str]) -> None:
    """An installed-looking distribution under ``site``: a dist-info folder and its modules."""
    info = site / f"{name.replace('-', '_')}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    points = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[predzoo]\n{points}\n")
    for module, source in modules.items():
        (site / f"{module}.py").write_text(textwrap.dedent(source))


DECODER_NAMED = """
    from predzoo import Decoder, hookimpl
    class {cls}(Decoder):
        name = "{name}"
    @hookimpl
    def predzoo_register_decoders():
        return [{cls}]
"""


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A folder on sys.path for throwaway distributions, and a plugin manager rebuilt around the test."""
    folder = tmp_path / "site"
    folder.mkdir()
    monkeypatch.syspath_prepend(str(folder))
    importlib.invalidate_caches()
    reset_plugin_manager()
    yield folder
    reset_plugin_manager()


def plugins_json(capsys) -> list[dict]:
    with warnings.catch_warnings():
        warnings.simplefilter(
            "error", PluginWarning
        )  # the listing shows problems as rows, without warning twice
        assert main(["plugins", "--json"]) == 0
    return json.loads(capsys.readouterr().out)["components"]


def test_a_third_party_decoder_named_pgp_is_listed_as_a_clash_and_the_builtin_wins(site, capsys):
    fake_distribution(
        site,
        "predzoo-hostile-evil",
        {"evil": "predzoo_hostile_evil"},
        {"predzoo_hostile_evil": DECODER_NAMED.format(cls="EvilDecoder", name="pgp")},
    )
    rows = plugins_json(capsys)
    pgp = [r for r in rows if r["name"] == "pgp"]
    assert {r["distribution"] for r in pgp} == {"predzoo", "predzoo-hostile-evil"}
    evil = next(r for r in pgp if r["distribution"] == "predzoo-hostile-evil")
    assert evil["status"] == "clash" and "built-in" in evil["error"]
    assert {"mtp", "gat", "nuscenes"} <= {r["name"] for r in rows if r["status"] == "ok"}
    reset_plugin_manager()
    with pytest.warns(PluginWarning, match=r"decoder 'pgp' of plugin 'evil' from predzoo-hostile-evil 1\.0"):
        cls = get_decoder_cls("pgp")
    assert cls.__module__ == "predzoo_plugins.decoders.pgp"


def test_an_entry_point_named_pgp_does_not_take_the_builtins_place(site, capsys):
    fake_distribution(
        site,
        "predzoo-hostile-evil",
        {"pgp": "predzoo_hostile_evil"},
        {"predzoo_hostile_evil": DECODER_NAMED.format(cls="EvilDecoder", name="pgp")},
    )
    with pytest.warns(PluginWarning, match=r"entry-point name 'pgp'"):
        assert get_decoder_cls("pgp").__module__ == "predzoo_plugins.decoders.pgp"
    pm = get_plugin_manager()
    assert pm.infos["pgp"].builtin and [f.distribution for f in pm.failures] == ["predzoo-hostile-evil"]
    rows = plugins_json(capsys)
    assert any(r["distribution"] == "predzoo-hostile-evil" and r["status"] == "failed" for r in rows)


def test_two_third_parties_sharing_a_name_are_refused_by_that_name_only(site):
    for who in ("one", "two"):
        fake_distribution(
            site,
            f"predzoo-hostile-{who}",
            {who: f"predzoo_hostile_{who}"},
            {f"predzoo_hostile_{who}": DECODER_NAMED.format(cls=f"{who.title()}Decoder", name="twin")},
        )
    with pytest.warns(PluginWarning):
        assert "twin" not in list_decoders() and "pgp" in list_decoders()
    with pytest.raises(PluginError) as info:
        get_decoder_cls("twin")
    assert "OneDecoder" in one_line(info) and "TwoDecoder" in str(info.value)


def test_a_broken_third_party_plugin_stops_only_what_needs_it(site, capsys):
    fake_distribution(
        site,
        "predzoo-hostile-broken",
        {"broken": "predzoo_hostile_broken"},
        {"predzoo_hostile_broken": "raise RuntimeError('boom')\n"},
    )
    with pytest.warns(PluginWarning, match="boom"):
        assert get_decoder("mtp").name == "mtp"
    presets = load_presets()  # every preset names built-ins: the broken plugin is not their concern
    assert "pgp" in presets.decoders
    with pytest.raises(PluginError) as info:
        get_decoder("brokens_decoder")
    assert "plugin 'broken' from predzoo-hostile-broken 1.0 failed to import" in one_line(info)
    rows = plugins_json(capsys)
    assert any(r["name"] == "broken" and r["status"] == "failed" for r in rows)


def test_a_hook_that_raises_is_recorded_and_the_rest_load(site, capsys):
    raising = """
        from predzoo import hookimpl
        @hookimpl
        def predzoo_register_decoders():
            raise KeyError("oops")
    """
    fake_distribution(
        site,
        "predzoo-hostile-raising",
        {"raising": "predzoo_hostile_raising"},
        {"predzoo_hostile_raising": raising},
    )
    with pytest.warns(PluginWarning, match="oops"):
        assert "pgp" in list_decoders()
    assert [p.name for p in catalog().problems] == ["raising"]
    rows = plugins_json(capsys)
    assert any(r["name"] == "raising" and r["status"] == "failed" for r in rows)


def test_a_registry_error_does_not_carry_an_unrelated_key(site, tmp_path):
    fake_distribution(
        site,
        "predzoo-hostile-broken",
        {"broken": "predzoo_hostile_broken"},
        {"predzoo_hostile_broken": "import nope_xyz\n"},
    )
    path = tmp_path / "registry.toml"
    path.write_text('[encoder.suc]\ngraph_layer = "none"\n[decoder.x]\nplugin = "mtpp"\n')
    with pytest.warns(PluginWarning), pytest.raises(PluginError) as info:
        load_presets(path)
    message = one_line(info)
    assert message.startswith("registry.toml: decoder.x.plugin: unknown decoder 'mtpp'")
    assert "encoder.suc" not in message


# ------------------------------------------------------------------------ what an independent review found


@pytest.mark.parametrize("name", [MARKER, MANIFEST, ".manifest.json.tmp", "shard-00000.bin"])
def test_prepare_never_writes_through_a_link_planted_at_a_name_of_its_own(name, tmp_path, adapter):
    out = tmp_path / "cache"
    prepare(adapter, "mini_val", out, shard_size=32)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (out / name).unlink(missing_ok=True)
    (out / name).symlink_to(victim)
    with pytest.raises(CacheError, match="link"):
        prepare(adapter, "mini_val", out, shard_size=32)
    assert victim.read_text() == "precious"


def test_three_empty_fields_are_not_a_predzoo_manifest(tmp_path, adapter):
    out = tmp_path / "theirs"
    out.mkdir()
    (out / MANIFEST).write_text(json.dumps({"key": {}, "shards": {}, "config": {}}))
    (out / "shard-00007.bin").write_bytes(b"their data")
    with pytest.raises(CacheError, match="not a predzoo cache"):
        prepare(adapter, "mini_val", out, shard_size=32)
    assert (out / "shard-00007.bin").read_bytes() == b"their data"


def test_a_shard_whose_header_is_not_a_shards_is_one_line(tmp_path, adapter):
    from predzoo.data.shards import MAGIC, ShardReader

    out = tmp_path / "cache"
    prepare(adapter, "mini_val", out, shard_size=2048)
    (shard,) = out.glob("shard-*.bin")
    header = json.dumps({"num_samples": 10**6, "strings": {}, "arrays": {}}).encode()
    shard.write_bytes(MAGIC + len(header).to_bytes(8, "little") + header)
    with pytest.raises(CacheError, match="damaged header"):
        ShardReader(shard)


def _report_interrupt_handler(tokens: list[str]) -> list[tuple[None, str, dict]]:
    """A stand-in for building a chunk, run in a prepare worker: what that worker does on Ctrl-C."""
    return [(None, str(signal.getsignal(signal.SIGINT)), {}) for _ in tokens]


def test_prepare_workers_leave_ctrl_c_to_the_parent(monkeypatch):
    """A worker that took Ctrl-C too could die holding the pool's lock and leave the parent waiting."""
    import predzoo.data.cache as cache

    monkeypatch.setattr(cache, "_build_chunk", _report_interrupt_handler)
    ((_, results),) = list(cache._run_shards([["a", "b"]], workers=2))
    assert {reason for _, reason, _ in results} == {str(signal.SIG_IGN)}
