"""Shared fixtures: the known-geometry dataroot, written once per test session, its adapter, and the
caches of its two splits."""

from __future__ import annotations

import pytest
from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter

from predzoo.data.cache import prepare
from predzoo.synth.fixture import VERSION, write_fixture


@pytest.fixture(scope="session")
def fixture_root(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("fixture") / "nuscenes")


@pytest.fixture(scope="session")
def adapter(fixture_root):
    return NuScenesAdapter(fixture_root, VERSION)


@pytest.fixture(scope="session")
def fixture_caches(adapter, tmp_path_factory):
    """The fixture's ``mini_train`` and ``mini_val`` caches, prepared once (tests only read them)."""
    root = tmp_path_factory.mktemp("caches")
    prepare(adapter, "mini_train", root / "train")
    prepare(adapter, "mini_val", root / "val")
    return root / "train", root / "val"


@pytest.fixture(scope="session")
def sumo_tiny(tmp_path_factory):
    """SUMO-town's ``tiny`` preset, seed 0, simulated once per session (tests only read it)."""
    pytest.importorskip("sumolib")
    pytest.importorskip("sumo")
    from predzoo.synth.sumo_town import synthesize

    return synthesize(tmp_path_factory.mktemp("sumo-tiny") / "sumo-town-tiny-seed0", "tiny", seed=0)
