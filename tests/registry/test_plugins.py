"""The plugin system: hook specs, entry-point loading, the registry, registry.toml, ``predzoo plugins``."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest
import torch

from predzoo import hookspecs
from predzoo.cli import main
from predzoo.errors import PluginError
from predzoo.registry import (
    DISABLE_AUTOLOAD_ENV,
    build_plugin_manager,
    catalog,
    get_decoder,
    get_decoder_cls,
    get_graph_layer,
    get_plugin_manager,
    list_datasets,
    list_decoders,
    list_graph_layers,
    load_presets,
    packaged_registry,
    registry_path,
    reset_plugin_manager,
)
from predzoo.registry.plugin_manager import PluginWarning

ROOT = Path(__file__).resolve().parents[2]
BUILTIN_DECODERS = ["covernet", "goals_lv", "lv_only", "mtp", "mtr", "multipath", "pgp", "traversal_only"]
#: the registry's decoder presets: one per plugin, and CoverNet at ε = 2 and 8 m besides its default 4
DECODER_PRESETS = sorted([*BUILTIN_DECODERS, "covernet_eps2", "covernet_eps8"])


@pytest.fixture
def fresh_manager():
    """Rebuild the process-wide plugin manager for this test only."""
    reset_plugin_manager()
    yield
    reset_plugin_manager()


def fake_distribution(root: Path, name: str, entry_points: dict[str, str], modules: dict[str, str]) -> None:
    """Write an installed-looking distribution (dist-info + modules) under ``root``."""
    info = root / f"{name.replace('-', '_')}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[predzoo]\n{lines}\n")
    for module, source in modules.items():
        (root / f"{module}.py").write_text(textwrap.dedent(source))


@pytest.fixture
def site(tmp_path, monkeypatch, fresh_manager):
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    return tmp_path


GOOD_DECODER = """
    from predzoo import Decoder, hookimpl
    class {cls}(Decoder):
        name = "{name}"
    @hookimpl
    def predzoo_register_decoders():
        return [{cls}]
"""


# --- hook specs ---------------------------------------------------------------------------------------


def test_every_hookspec_is_documented():
    specs = [f for name, f in vars(hookspecs).items() if name.startswith("predzoo_") and callable(f)]
    assert {f.__name__ for f in specs} >= {
        "predzoo_register_graph_layers",
        "predzoo_register_decoders",
        "predzoo_register_datasets",
        "predzoo_register_leaderboard_rows",
    }
    for spec in specs:
        doc = inspect.getdoc(spec) or ""
        assert doc.startswith("Called"), spec.__name__
        assert ":returns:" in doc and "Example" in doc, spec.__name__
        for arg in inspect.signature(spec).parameters:
            assert f":param {arg}:" in doc, f"{spec.__name__} does not document {arg}"


# --- registry lookups ---------------------------------------------------------------------------------


def test_builtins_come_from_predzoos_own_entry_points():
    assert list_decoders() == BUILTIN_DECODERS
    assert list_graph_layers() == ["gat", "gcn", "none"]
    assert list_decoders(include="*_only") == ["lv_only", "traversal_only"]
    assert list_decoders(exclude=["p*", "m*", "c*"]) == ["goals_lv", "lv_only", "traversal_only"]
    assert isinstance(list_datasets(), list)
    for comp in catalog().components["decoder"].values():
        assert comp.plugin.builtin and comp.plugin.distribution == "predzoo"
        assert comp.cls.__module__.startswith("predzoo_plugins.decoders.")


def test_get_decoder_builds_with_checked_options():
    dec = get_decoder("pgp", train_samples=64)
    assert dec.config.train_samples == 64 and get_decoder_cls("pgp").Config().eval_samples == 1000
    with pytest.raises(
        PluginError,
        match=r"unknown decoder 'pgpp' \(registered decoders: covernet, goals_lv, .*did you mean 'pgp'",
    ):
        get_decoder("pgpp")
    with pytest.raises(PluginError, match=r"unknown key 'train_sample'.*did you mean 'train_samples'"):
        get_decoder("pgp", train_sample=3)
    with pytest.raises(PluginError, match="train_samples: expected int, got str"):
        get_decoder("pgp", train_samples="3")


@pytest.mark.parametrize("name", ["gcn", "gat"])
def test_graph_layers_batched_equals_per_graph(name):
    torch.manual_seed(0)
    layer = get_graph_layer(name, 8)
    assert repr(layer).startswith(f"{type(layer).__name__}(8, 8")
    x = torch.randn(7, 8)
    e1 = torch.tensor([[0, 1, 1, 2], [1, 0, 2, 1]])
    e2 = torch.tensor([[0, 1, 2, 3, 1, 2, 3, 0], [1, 2, 3, 0, 0, 1, 2, 3]])
    both = layer(x, torch.cat([e1, e2 + 3], 1))
    torch.testing.assert_close(both[:3], layer(x[:3], e1))
    torch.testing.assert_close(both[3:], layer(x[3:], e2))
    assert torch.equal(get_graph_layer("none", 8)(x, e1), x)


# --- entry-point loading ------------------------------------------------------------------------------


def test_third_party_plugin_is_found_through_its_entry_point(site):
    fake_distribution(
        site,
        "predzoo-demo",
        {"demo": "predzoo_demo"},
        {"predzoo_demo": GOOD_DECODER.format(cls="DemoDecoder", name="demo")},
    )
    comp = catalog(get_plugin_manager()).components["decoder"]["demo"]
    assert (
        comp.plugin.distribution == "predzoo-demo"
        and comp.plugin.version == "1.0"
        and not comp.plugin.builtin
    )
    assert "demo" in list_decoders()


def test_autoload_can_be_disabled(site, monkeypatch):
    fake_distribution(
        site,
        "predzoo-demo",
        {"demo": "predzoo_demo"},
        {"predzoo_demo": GOOD_DECODER.format(cls="DemoDecoder", name="demo")},
    )
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    assert list_decoders() == BUILTIN_DECODERS


def test_plugin_failing_to_import_is_named_and_others_still_load(site):
    fake_distribution(
        site,
        "predzoo-broken",
        {"broken": "predzoo_broken"},
        {"predzoo_broken": "import no_such_module_xyz\n"},
    )
    with pytest.raises(
        PluginError,
        match=r"plugin 'broken' from predzoo-broken 1.0 failed to import: ModuleNotFoundError.*no_such_module_xyz",
    ):
        get_plugin_manager(strict=True)
    pm = get_plugin_manager(strict=False)
    assert [f.name for f in pm.failures] == ["broken"]
    assert sorted(catalog(pm).components["decoder"]) == BUILTIN_DECODERS


def test_cli_reports_a_failing_plugin_in_one_line(site, capsys):
    fake_distribution(
        site,
        "predzoo-broken",
        {"broken": "predzoo_broken"},
        {"predzoo_broken": "raise RuntimeError('boom')\n"},
    )
    assert main(["plugins"]) == 0  # the listing shows the failure as a row instead of aborting
    out = capsys.readouterr().out
    assert "broken" in out and "failed" in out
    reset_plugin_manager()
    with pytest.warns(PluginWarning, match="boom"):
        get_decoder("pgp")  # a command that does not need the broken plugin works
    with pytest.raises(PluginError, match="boom"):
        get_decoder("demo")
    registry = registry_with(site / "needs-demo", '[decoder.demo]\nplugin = "demo"\n')
    assert main(["plugins", "--params", "--registry", str(registry)]) == 1  # one that might, stops
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "plugin 'broken' from predzoo-broken 1.0 failed to import" in err


def test_two_classes_with_one_name_are_an_error_naming_both(site):
    fake_distribution(
        site,
        "predzoo-one",
        {"one": "predzoo_one"},
        {"predzoo_one": GOOD_DECODER.format(cls="OneDecoder", name="clash")},
    )
    fake_distribution(
        site,
        "predzoo-two",
        {"two": "predzoo_two"},
        {"predzoo_two": GOOD_DECODER.format(cls="TwoDecoder", name="clash")},
    )
    with pytest.raises(
        PluginError,
        match=r"decoder 'clash' is registered twice: .*OneDecoder by plugin 'one' from predzoo-one 1.0 and .*TwoDecoder by plugin 'two' from predzoo-two 1.0",
    ):
        get_decoder_cls("clash")


def test_a_builtin_name_cannot_be_taken_over(site):
    fake_distribution(
        site,
        "predzoo-evil",
        {"evil": "predzoo_evil"},
        {"predzoo_evil": GOOD_DECODER.format(cls="EvilDecoder", name="pgp")},
    )
    with pytest.warns(
        PluginWarning, match=r"decoder 'pgp' of plugin 'evil' from predzoo-evil 1.0 .*set aside.*PGPDecoder"
    ):
        assert get_decoder_cls("pgp").__module__ == "predzoo_plugins.decoders.pgp"


def test_misspelt_hook_and_bad_arguments_are_blamed_on_the_plugin(site):
    typo = """
        from predzoo import hookimpl
        @hookimpl
        def predzoo_register_decoder():
            return []
    """
    fake_distribution(site, "predzoo-typo", {"typo": "predzoo_typo"}, {"predzoo_typo": typo})
    pm = build_plugin_manager()
    assert pm.failures[0].name == "typo" and "unknown hook 'predzoo_register_decoder'" in pm.failures[0].error
    assert "typo" not in pm.infos


def test_entry_point_name_clash_is_an_error(site):
    fake_distribution(
        site, "predzoo-a", {"same": "predzoo_a"}, {"predzoo_a": GOOD_DECODER.format(cls="ADecoder", name="a")}
    )
    fake_distribution(
        site, "predzoo-b", {"same": "predzoo_b"}, {"predzoo_b": GOOD_DECODER.format(cls="BDecoder", name="b")}
    )
    pm = build_plugin_manager()
    assert len(pm.failures) == 1 and "both use the entry-point name 'same'" in pm.failures[0].error


def test_a_hook_returning_a_non_decoder_is_named(site):
    bad = """
        from predzoo import hookimpl
        @hookimpl
        def predzoo_register_decoders():
            return [int]
    """
    fake_distribution(site, "predzoo-bad", {"bad": "predzoo_bad"}, {"predzoo_bad": bad})
    with pytest.warns(
        PluginWarning, match=r"plugin 'bad' from predzoo-bad 1\.0.*not a predzoo\.Decoder subclass"
    ):
        assert list_decoders() == BUILTIN_DECODERS


# --- registry.toml ------------------------------------------------------------------------------------


def test_registry_toml_presets_and_tables():
    presets = load_presets(ROOT / "registry.toml")
    assert list(presets.encoders) == ["suc", "suc_prox", "suc_prox_attn", "gcn1", "gcn2", "gat1", "gat2"]
    assert sorted(presets.decoders) == DECODER_PRESETS
    assert presets.decoder("covernet_eps2").plugin == "covernet"
    assert presets.decoder("covernet_eps2").options["epsilon"] == 2.0
    gat2 = presets.encoder("gat2").config
    assert (gat2.proximal_edges, gat2.agent_attention, gat2.graph_layer, gat2.num_layers) == (
        True,
        True,
        "gat",
        2,
    )
    assert not presets.encoder("suc").config.proximal_edges
    assert presets.decoder("pgp").options["train_samples"] == 200
    tables = presets.tables()
    assert set(tables) == {
        "encoder_ablation",
        "decoder_ablation",
        "lateral_diversity",
        "longitudinal_diversity",
        "heads",
    }
    assert [r.encoder for r in tables["encoder_ablation"].rows] == list(presets.encoders)
    assert [r.decoder for r in tables["decoder_ablation"].rows] == [
        "mtp",
        "lv_only",
        "traversal_only",
        "goals_lv",
        "pgp",
    ]
    assert tables["decoder_ablation"].rows[-1].paper["minADE_10"] == 1.01


def registry_with(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "registry.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            '[encoder.gat2]\nnum_layers = "2"\n',
            r"registry.toml: encoder.gat2.num_layers: expected int, got str",
        ),
        (
            "[encoder.gat2]\nnum_layer = 2\n",
            r"encoder.gat2: unknown key 'num_layer' .*did you mean 'num_layers'",
        ),
        (
            '[encoder.x]\ngraph_layer = "gatt"\n',
            r"encoder.x.graph_layer: unknown graph layer 'gatt' .*did you mean 'gat'",
        ),
        ("[encoder.x.graph_layer_options]\nhead = 2\n", r"encoder.x.graph_layer_options: unknown key 'head'"),
        ('[decoder.fast]\nplugin = "pgq"\n', r"decoder.fast.plugin: unknown decoder 'pgq'"),
        ("[decoder.pgp]\ntrain_samples = 1.5\n", r"decoder.pgp.train_samples: expected int, got float"),
        ('[decoder.pgp]\npolicy_hidden = ["a", 2]\n', r"decoder.pgp.policy_hidden: expected list of int"),
        (
            "[decoder.pgp]\ntrain_samples = 5\n",
            r"registry.toml: decoder.pgp: train_samples \(5\) must be >= num_modes \(10\)",
        ),
        ("[encoders.gat2]\n", r"top level: unknown key 'encoders'.*did you mean 'encoder'"),
        (
            '[encoder.e]\n[decoder.d]\nplugin = "mtp"\n[leaderboard.t]\nrows = [{ encoder = "e", decoder = "dd" }]\n',
            r"leaderboard.t.rows\[0\].decoder: unknown decoder preset 'dd'",
        ),
        ("[leaderboard.t]\ncolumns = []\n", r"leaderboard.t: unknown key 'columns'"),
        ("[encoder.gat2\n", r"invalid TOML"),
    ],
)
def test_registry_errors_name_the_key(tmp_path, text, message):
    with pytest.raises(PluginError, match=message):
        load_presets(registry_with(tmp_path, text))


def test_registry_found_through_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(
        "PREDZOO_REGISTRY", str(registry_with(tmp_path, '[encoder.tiny]\ngraph_layer = "none"\n'))
    )
    assert list(load_presets().encoders) == ["tiny"]


def test_registry_lookup_order_ends_at_the_packaged_copy(tmp_path, monkeypatch):
    monkeypatch.delenv("PREDZOO_REGISTRY", raising=False)
    monkeypatch.chdir(tmp_path)  # no registry.toml here
    assert registry_path() == packaged_registry()
    # the packaged copy is the top-level file itself, not a second copy kept by hand
    assert packaged_registry().read_bytes() == (ROOT / "registry.toml").read_bytes()
    assert "gat2" in load_presets().encoders
    local = registry_with(tmp_path, '[encoder.here]\ngraph_layer = "none"\n')
    assert registry_path().resolve() == local.resolve() and list(load_presets().encoders) == ["here"]
    env = registry_with(tmp_path / "elsewhere", '[encoder.env]\ngraph_layer = "none"\n')
    monkeypatch.setenv("PREDZOO_REGISTRY", str(env))
    assert list(load_presets().encoders) == ["env"]
    explicit = registry_with(tmp_path / "explicit", '[encoder.given]\ngraph_layer = "none"\n')
    assert list(load_presets(explicit).encoders) == ["given"]


# --- the command --------------------------------------------------------------------------------------


def test_plugins_command_table_json_and_params(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    assert main(["plugins"]) == 0
    table = capsys.readouterr().out
    for name in [*BUILTIN_DECODERS, "gat", "gcn", "none", "predzoo", "predzoo_plugins.decoders.pgp"]:
        assert name in table
    assert main(["plugins", "--json", "--params"]) == 0
    data = json.loads(capsys.readouterr().out)
    rows = {(r["kind"], r["name"]): r for r in data["components"]}
    assert rows[("decoder", "pgp")]["distribution"] == "predzoo" and rows[("graph_layer", "gat")]["builtin"]
    params = data["parameters"]
    assert set(params) == set(load_presets().encoders) and set(params["gat2"]) == set(DECODER_PRESETS)
    assert params["gat2"]["pgp"] > params["suc"]["pgp"] > 0
    assert main(["plugins", "--requirements"]) == 0


def test_parameter_tables_fit_a_narrow_terminal_and_add_up(capsys, monkeypatch):
    """Every count is printed whole at 80 columns, and an encoder's plus a decoder's is the pair's total."""
    from predzoo.commands.plugins import parameter_counts, parameter_parts

    parts, totals = parameter_parts(), parameter_counts()
    assert all(sum(parts[e][d]) == totals[e][d] for e in totals for d in totals[e])
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["plugins", "--params"]) == 0
    out = capsys.readouterr().out.split("encoder parameters")[1]
    for enc, by_dec in parts.items():
        assert f"{next(iter(by_dec.values()))[0]:,}" in out, enc
    for dec in DECODER_PRESETS:
        assert f"{parts['gat2'][dec][1]:,}" in out, dec
    assert "…" not in out and max(len(line) for line in out.splitlines()) <= 80


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("PREDZOO_SKIP_PIP_TESTS") == "1", reason="PREDZOO_SKIP_PIP_TESTS=1")
def test_example_plugin_installs_and_is_listed():
    """pip-install examples/predzoo-constvel into this environment, find it, uninstall it again."""
    example = ROOT / "examples" / "predzoo-constvel"
    pip = [sys.executable, "-m", "pip"]
    pytest.importorskip("setuptools")  # the example's build backend; offline and local, nothing else can fail
    install = subprocess.run(
        [*pip, "install", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-e", str(example)],
        capture_output=True,
        text=True,
    )
    assert install.returncode == 0, f"the example plugin does not install: {install.stderr.strip()[-600:]}"
    try:
        listing = subprocess.run(
            [sys.executable, "-m", "predzoo", "plugins", "--json"],
            capture_output=True,
            text=True,
            check=True,
            cwd=ROOT,
        )
        rows = {r["name"]: r for r in json.loads(listing.stdout)["components"]}
        assert (
            rows["constvel"]["distribution"] == "predzoo-constvel" and rows["constvel"]["kind"] == "decoder"
        )
        run = subprocess.run(
            [sys.executable, "-c", CONSTVEL_CHECK], capture_output=True, text=True, cwd=ROOT, check=False
        )
        assert run.returncode == 0, run.stderr
    finally:
        subprocess.run([*pip, "uninstall", "-y", "-q", "predzoo-constvel"], capture_output=True, check=False)
    after = subprocess.run(
        [sys.executable, "-m", "predzoo", "plugins", "--json"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    assert "constvel" not in after.stdout


CONSTVEL_CHECK = """
import torch
from predzoo.registry import build_predictor
from predzoo.data.batch import collate
from predzoo.registry import plugin_leaderboard_rows
from predzoo.testing import random_batch_samples
batch = collate(random_batch_samples(0, 3))
model = build_predictor("gat2", "constvel")
pred = model(batch)
assert pred.traj.shape == (3, 1, 12, 2) and torch.allclose(pred.probs, torch.ones(3, 1))
speed = batch.target_hist[:, -1, 2] / 2.0  # metres per 0.5 s step, straight ahead (+y)
assert torch.allclose(pred.traj[:, 0, 0], torch.stack([torch.zeros(3), speed], -1), atol=1e-4)
assert torch.isfinite(model.loss(batch, pred)["ade"])
assert [r.decoder for r in plugin_leaderboard_rows()] == ["constvel"]
"""


def test_pyproject_lists_every_package():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(project["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "predzoo").rglob("__init__.py")}
    found |= {
        ".".join(("predzoo_plugins", *p.parent.relative_to(ROOT / "plugins").parts))
        for p in (ROOT / "plugins").rglob("__init__.py")
    }
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"
    entry = project["project"]["entry-points"]["predzoo"]
    for module in entry.values():
        importlib.import_module(module)
