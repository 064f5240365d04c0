"""Shared fixtures: the known-geometry dataroot, written once per test session, and its adapter."""

from __future__ import annotations

import pytest
from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter

from predzoo.synth.fixture import VERSION, write_fixture


@pytest.fixture(scope="session")
def fixture_root(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("fixture") / "nuscenes")


@pytest.fixture(scope="session")
def adapter(fixture_root):
    return NuScenesAdapter(fixture_root, VERSION)
