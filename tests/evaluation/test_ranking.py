"""Mode ranking of the sampling decoders: cluster size with a documented tie-break (spread, then index),
and the reference's Ward-criterion ranking as an option, checked against a plain per-sample oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predzoo.model.sampling_decoder import (
    SamplingConfig,
    SamplingDecoder,
    cluster_spread,
    size_order,
    ward_ranks,
)


class Clusterer(SamplingDecoder):
    """Only ``summarise``: the part of a sampling decoder under test."""

    name = "clusterer"
    Config = SamplingConfig


def blobs(sizes: list[int], spreads: list[float], seed: int = 0) -> torch.Tensor:
    """(1, S, 12, 2) samples: one well separated blob per cluster, of the given size and spread."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for i, (n, sd) in enumerate(zip(sizes, spreads, strict=True)):
        centre = torch.zeros(12, 2)
        centre[:, 0] = 100.0 * i
        parts.append(centre + sd * torch.randn(n, 12, 2, generator=g))
    return torch.cat(parts)[None]


def test_equal_sizes_rank_the_tighter_cluster_first():
    sizes, spreads = [10, 10, 5, 10], [2.0, 0.5, 0.1, 1.0]
    samples = blobs(sizes, spreads)
    dec = Clusterer(SamplingConfig(train_samples=35, eval_samples=35, num_modes=4))
    pred = dec.summarise(samples, torch.Generator().manual_seed(0))
    torch.testing.assert_close(pred.probs[0], torch.tensor([10, 10, 10, 5]) / 35.0)
    first_x = pred.traj[0, :, 0, 0]  # the blobs sit at x = 0, 100, 200, 300
    np.testing.assert_allclose(first_x.numpy(), [100.0, 300.0, 0.0, 200.0], atol=5.0)


def test_size_order_is_lexicographic_and_then_by_index():
    counts = torch.tensor([[3, 5, 3, 3, 0, 0]])
    spread = torch.tensor([[1.0, 9.0, 0.5, 1.0, float("inf"), float("inf")]])
    assert size_order(counts, spread).tolist() == [[1, 2, 0, 3, 4, 5]]


def test_cluster_spread_is_the_mean_squared_distance_and_inf_when_empty():
    points = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [5.0, 5.0]]])
    labels = torch.tensor([[0, 0, 1]])
    centres = torch.tensor([[[1.0, 0.0], [5.0, 5.0], [9.0, 9.0]]])
    spread = cluster_spread(points, labels, centres)
    assert spread[0, :2].tolist() == [1.0, 0.0] and spread[0, 2] == float("inf")


def ward_oracle(counts: list[float], centres: list[np.ndarray]) -> list[int]:
    """The reference's ranking, written out per sample: 1-based ranks, K = least likely."""
    ids = list(range(len(counts)))
    n, c = list(counts), [np.asarray(x, float) for x in centres]
    ranks = [1] * len(ids)
    for rank in range(len(ids), 1, -1):
        best = None
        for a in range(len(ids)):
            for b in range(len(ids)):
                if a == b:
                    continue
                d = n[a] * n[b] / (n[a] + n[b]) * float(np.linalg.norm(c[a] - c[b]))
                if best is None or d < best[0]:
                    best = (d, a, b)
        _, a, b = best
        gone, keep = (a, b) if n[a] <= n[b] else (b, a)
        ranks[ids[gone]] = rank
        c[keep] = (n[keep] * c[keep] + n[gone] * c[gone]) / (n[keep] + n[gone])
        n[keep] += n[gone]
        del ids[gone], n[gone], c[gone]
    return ranks


@pytest.mark.parametrize("seed", range(6))
def test_ward_ranks_match_the_reference_algorithm(seed):
    g = np.random.default_rng(seed)
    b, k, d = 4, 10, 24
    counts = g.integers(1, 60, size=(b, k)).astype(float)
    if seed % 2:
        counts[:, :4] = 20.0  # ties in size
    centres = g.normal(size=(b, k, d)) * g.uniform(0.5, 5.0, size=(b, k, 1))
    ours = ward_ranks(torch.as_tensor(counts), torch.as_tensor(centres)) + 1
    for i in range(b):
        assert ours[i].tolist() == ward_oracle(list(counts[i]), list(centres[i]))
    assert sorted(ours[0].tolist()) == list(range(1, k + 1))


def test_ward_option_gives_reciprocal_rank_scores_most_likely_first():
    samples = blobs([10, 10, 5, 10], [2.0, 0.5, 0.1, 1.0])
    dec = Clusterer(SamplingConfig(train_samples=35, eval_samples=35, num_modes=4, ranking="ward"))
    pred = dec.summarise(samples, torch.Generator().manual_seed(0))
    expected = torch.tensor([1.0, 1 / 2, 1 / 3, 1 / 4])
    torch.testing.assert_close(pred.probs[0], expected / expected.sum())
    assert sorted(pred.aux["mode_counts"][0].tolist()) == [5, 10, 10, 10]
