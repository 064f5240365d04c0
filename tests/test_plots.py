"""Plots are written as valid PNGs of a sensible size, from a batch row or a bare SceneSample."""

from __future__ import annotations

import struct

import pytest
import torch
from matplotlib.figure import Figure

from predzoo.data.batch import collate
from predzoo.model.types import Prediction
from predzoo.plots import plot_metrics_bars, plot_sample

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, after checking the signature."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_MAGIC and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def samples(adapter):
    tokens = adapter.split_tokens("mini_val")
    return [adapter.build(t)[0] for t in tokens[:6]]


def test_plot_sample_with_modes_and_traversals_writes_a_png(samples, tmp_path):
    batch = collate(samples)
    g = torch.Generator().manual_seed(0)
    b, n = batch.size, batch.max_nodes
    traj = batch.target_future[:, None] + torch.randn(b, 10, 12, 2, generator=g).cumsum(2) * 0.3
    traversals = torch.randint(0, n, (b, 50, 6), generator=g)
    traversals[:, :, 4:] = -1  # ended early, as after the end state
    prediction = Prediction(
        traj=traj, probs=torch.softmax(torch.randn(b, 10, generator=g), -1), traversals=traversals
    )
    path = plot_sample((batch, 3), prediction, tmp_path / "plots" / "sample.png", title="fixture, row 3")
    assert path.is_file()
    width, height = png_size(path)
    assert 500 <= width <= 2000 and 500 <= height <= 2000
    assert 20_000 < path.stat().st_size < 2_000_000


def test_plot_sample_of_a_scene_sample_returns_a_figure(samples):
    fig = plot_sample(samples[0])
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    assert ax.get_xlim() == (-50.0, 50.0) and ax.get_ylim() == (-20.0, 80.0)
    assert ax.get_aspect() == 1.0
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert {"lane nodes", "successor edges", "proximal edges", "vehicles", "ground truth"} <= set(labels)


def test_metric_bars_write_a_png(tmp_path):
    results = {
        "pgp": [{"minADE_5": 1.3, "MissRate_2_5": 0.6}, {"minADE_5": 1.35, "MissRate_2_5": 0.62}],
        "mtp": {"minADE_5": 1.6, "MissRate_2_5": 0.7},
        "broken": None,
    }
    path = plot_metrics_bars(results, ["minADE_5", "MissRate_2_5"], tmp_path / "bars.png", title="decoders")
    width, height = png_size(path)
    assert width > 300 and height > 200 and path.stat().st_size > 10_000
