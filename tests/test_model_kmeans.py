"""Batched torch K-means against scikit-learn, on degenerate data, and reproducibly."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans

from predzoo.model.kmeans import batched_kmeans, cluster_means


def test_inertia_agrees_with_scikit_learn():
    x = torch.randn(8, 500, 8, generator=torch.Generator().manual_seed(0))
    ours = batched_kmeans(x, 10, 20, torch.Generator().manual_seed(0))
    ratios = np.array(
        [float(ours.inertia[i]) / KMeans(10, random_state=0).fit(x[i].numpy()).inertia_ for i in range(8)]
    )
    assert (ratios < 1.08).all(), ratios
    assert abs(ratios.mean() - 1.0) < 0.03, ratios


def test_result_is_consistent():
    x = torch.randn(3, 200, 6)
    r = batched_kmeans(x, 5, 50, torch.Generator().manual_seed(1))  # enough iterations to converge
    assert r.labels.shape == (3, 200) and r.centres.shape == (3, 5, 6)
    assert (r.counts.sum(-1) == 200).all()
    # (converged) points sit with their nearest centre, and each centre is the mean of its points
    assert (torch.cdist(x, r.centres).argmin(-1) == r.labels).float().mean() > 0.995
    for b in range(3):
        for k in range(5):
            torch.testing.assert_close(r.centres[b, k], x[b, r.labels[b] == k].mean(0), atol=1e-5, rtol=1e-5)
    inertia = ((x - r.centres.gather(1, r.labels[..., None].expand(-1, -1, 6))) ** 2).sum((1, 2))
    torch.testing.assert_close(r.inertia, inertia)


def test_identical_points_leave_empty_clusters_without_nan():
    x = torch.ones(2, 50, 4)
    x[1, :25] = 3.0
    r = batched_kmeans(x, 10, 5, torch.Generator().manual_seed(0))
    assert torch.isfinite(r.centres).all()
    assert int((r.counts[0] > 0).sum()) == 1 and int((r.counts[1] > 0).sum()) == 2
    assert (r.counts.sum(-1) == 50).all()


def test_seeded_runs_repeat_and_differ_across_seeds():
    x = torch.randn(4, 300, 5)
    a = batched_kmeans(x, 10, 10, torch.Generator().manual_seed(7))
    b = batched_kmeans(x, 10, 10, torch.Generator().manual_seed(7))
    assert torch.equal(a.labels, b.labels) and torch.equal(a.centres, b.centres)
    c = batched_kmeans(x, 10, 10, torch.Generator().manual_seed(8))
    assert not torch.equal(a.labels, c.labels)


def test_cluster_means_carry_gradient_to_members():
    x = torch.randn(1, 30, 2, requires_grad=True)
    r = batched_kmeans(x, 3, 5)
    means, counts = cluster_means(x, r.labels, 3, r.centres)
    means[0, 0].sum().backward()
    members = r.labels[0] == 0
    torch.testing.assert_close(
        x.grad[0, members], torch.full((int(members.sum()), 2), 1 / float(counts[0, 0]))
    )
    assert (x.grad[0, ~members] == 0).all()


def test_too_few_points():
    with pytest.raises(ValueError, match="at least"):
        batched_kmeans(torch.randn(1, 3, 2), 5)
