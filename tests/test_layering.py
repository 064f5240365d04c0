"""The house's floors: predzoo's packages import only from their own floor or below, the import graph has
no cycles, the model never looks components up by name, the core names no dataset, and the CLI answers
``--version`` and ``--help`` without importing torch."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "predzoo"
#: what the core imports when it takes a name other than ``__version__`` from ``predzoo`` itself: the
#: facade re-exports the plugin API from every floor, so only plugins (and users) may use it
FACADE = "predzoo (its re-exports)"


def _modules() -> dict[str, Path]:
    mods = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = path
    return mods


def _imports(path: Path, mods: dict[str, Path]) -> set[str]:
    """predzoo modules imported anywhere in ``path`` (functions included), except under TYPE_CHECKING."""
    tree = ast.parse(path.read_text())
    type_only = {
        id(sub)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for sub in ast.walk(node)
    }
    found: set[str] = set()
    here = path.relative_to(PACKAGE.parent).with_suffix("").parts
    package = here[:-1]  # a module's package, or the package an ``__init__`` is
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.level:  # relative: resolved against this package
            base = ".".join(package[: len(package) - node.level + 1])
            module = f"{base}.{node.module}" if node.module else base
            found.update(f"{module}.{a.name}" if f"{module}.{a.name}" in mods else module for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module == "predzoo":
            # the package root re-exports names from every floor (lazily); only its version is a plain value
            for a in node.names:
                sub = f"predzoo.{a.name}"
                found.add(sub if sub in mods else "predzoo" if a.name == "__version__" else FACADE)
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("predzoo"):
            names = [f"{node.module}.{a.name}" for a in node.names]
            found.update(n if n in mods else node.module for n in names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("predzoo."))
    out = {FACADE} & found
    for name in found - {FACADE}:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        if name:
            out.add(name)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(path, mods) - {name} for name, path in mods.items()}


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_cycle_finder_sees_a_cycle() -> None:
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_predzoo_imports_have_no_cycle() -> None:
    cycle = _find_cycle(_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_model_and_hook_specs_sit_below_the_registry() -> None:
    graph = _graph()
    for name, deps in graph.items():
        if name.startswith("predzoo.model") or name in ("predzoo.hookspecs", "predzoo.leaderboard_rows"):
            assert not {d for d in deps if d.startswith("predzoo.registry")}, name


#: predzoo's floors, lowest first: a module imports only from its own floor or below. Plain values and
#: checks sit at the bottom; reading data below the model that consumes it; the registry above the
#: model it builds; makers of data, scoring, plots, checkpoints, training, the steps of a run, the
#: leaderboard and the CLI above that, in this order.
FLOORS: tuple[tuple[str, ...], ...] = (
    (
        "predzoo",
        "predzoo.errors",
        "predzoo.lazy",
        "predzoo.files",
        "predzoo.geometry",
        "predzoo.schema",
        "predzoo.scene_config",
        "predzoo.options",
        "predzoo.seeding",
        "predzoo.machine",
        "predzoo.leaderboard_rows",
        "predzoo.hookspecs",
        "predzoo.run_config",
    ),
    ("predzoo.data",),
    ("predzoo.model", "predzoo.testing"),
    ("predzoo.registry",),
    ("predzoo.synth",),
    ("predzoo.evaluation",),
    ("predzoo.plots",),
    ("predzoo.checkpoints", "predzoo.zoo"),
    ("predzoo.training",),
    ("predzoo.pipeline",),
    ("predzoo.leaderboard",),
    ("predzoo.commands", "predzoo.cli", "predzoo.__main__"),
    (FACADE,),
)


def _floor(module: str) -> int:
    """The floor of a module: that of the longest package prefix named in :data:`FLOORS`."""
    if module == FACADE:
        return len(FLOORS) - 1
    best, level = "", -1
    for i, names in enumerate(FLOORS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > len(best):
                best, level = name, i
    assert level >= 0, f"{module} sits on no floor: add it to FLOORS"
    return level


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{name} -> {dep}" for name, deps in graph.items() for dep in deps if _floor(dep) > _floor(name)
    )


def test_the_floor_check_sees_an_arrow_that_runs_up() -> None:
    assert upward_imports({"predzoo.data.cache": {"predzoo.registry.components"}}) == [
        "predzoo.data.cache -> predzoo.registry.components"
    ]
    assert upward_imports({"predzoo.registry.components": {"predzoo.data.adapter"}}) == []


def test_every_import_runs_down_the_floors() -> None:
    assert upward_imports(_graph()) == []


def test_relative_imports_and_the_facade_are_seen(tmp_path) -> None:
    graph = _graph()
    assert "predzoo.synth.sumo_town.presets" in graph["predzoo.synth.sumo_town.cli"]  # ``from .presets``
    assert upward_imports({"predzoo.data.cache": {FACADE}}) == [f"predzoo.data.cache -> {FACADE}"]


def test_dataset_readers_import_no_data_maker() -> None:
    """A plugin's adapter reads data; writers of data (SUMO-town, the nuScenes-format writer) stay apart,
    imported only inside ``synthesize_sumo_town``, the hook that writes."""
    plugins = PACKAGE.parent / "plugins"
    readers = [p for p in plugins.rglob("*.py") if p.name in ("adapter.py", "__init__.py", "submission.py")]
    found = [
        f"{p.relative_to(plugins)}: {n.module}"
        for p in readers
        for n in ast.parse(p.read_text()).body
        if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("predzoo.synth")
    ]
    assert found == []


def test_the_readers_facts_of_the_format_are_the_writers() -> None:
    """The reader and the writer of the nuScenes format keep their own copies (a reader imports no
    maker), so they must agree: the tables the devkit loads, the maps' fixed canvases."""
    from predzoo_plugins.datasets.nuscenes.adapter import TABLES as read
    from predzoo_plugins.datasets.nuscenes.evaluation import MAP_DIMS

    from predzoo.synth.nuscenes_format import MAP_SIZES
    from predzoo.synth.nuscenes_format import TABLES as written

    assert read == written
    assert MAP_DIMS == MAP_SIZES


def dataset_branches(tree: ast.AST, names: set[str]) -> list[int]:
    """Lines that compare something with a dataset's name (a literal, or a constant named like one)."""

    def names_a_dataset(node: ast.AST) -> bool:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value in names
        ident = (
            node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""
        )
        return ident.lower() in names or ident in {"DEFAULT_DATASET"}

    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(
            isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn)) for op in node.ops
        ):
            if any(names_a_dataset(side) for side in (node.left, *node.comparators)):
                found.append(node.lineno)
        elif isinstance(node, ast.match_case) and names_a_dataset(
            getattr(node.pattern, "value", node.pattern)
        ):
            found.append(node.pattern.lineno)
    return found


def test_the_branch_finder_sees_a_dataset_branch() -> None:
    code = 'if dataset == "nuscenes":\n    pass\nif DEFAULT_DATASET != d:\n    pass\nx = "av2"\n'
    assert dataset_branches(ast.parse(code), {"nuscenes", "av2"}) == [1, 3]


def test_the_core_names_no_dataset_in_a_branch() -> None:
    """Every dataset is a plugin: the core reaches one only through the adapter's hooks."""
    from predzoo.registry import list_datasets

    names = {*list_datasets(), "nuscenes", "av2"}
    found = [
        f"{path.relative_to(PACKAGE.parent)}:{line}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for line in dataset_branches(ast.parse(path.read_text()), names)
    ]
    assert found == []


HEAVY = ("torch", "torch_geometric", "nuscenes", "matplotlib", "scipy")


@pytest.mark.parametrize(
    "argv",
    [
        ["--version"],
        ["--help"],
        *(
            [c, "--help"]
            for c in (
                "run",
                "train",
                "data",
                "leaderboard",
                "evaluate",
                "submit",
                "show",
                "checkpoint",
                "plugins",
            )
        ),
    ],
)
def test_the_cli_answers_without_importing_torch(argv: list[str]) -> None:
    """What a CLI start costs is what it imports: ``--version`` and every ``--help`` stay off torch."""
    code = (
        "import json, sys\n"
        "from predzoo.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        f"heavy = sorted(m for m in {HEAVY!r} if m in sys.modules)\n"
        "print(json.dumps(heavy), file=sys.stderr)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(done.stderr.strip().splitlines()[-1]) == []


def test_listing_the_plugins_imports_torch_alone_of_the_heavy_modules() -> None:
    """Decoders and graph layers are ``nn.Module`` subclasses, so ``predzoo plugins`` needs torch; nothing
    else heavy (torch-geometric, the devkit, scipy, matplotlib, the data makers) is loaded to list them."""
    code = (
        "import json, sys, io, contextlib\n"
        "from predzoo.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    main(['plugins'])\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in"
        " ('torch_geometric', 'nuscenes', 'scipy', 'matplotlib') or m.startswith('predzoo.synth'))))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []
