"""Batched torch K-means against scikit-learn, on degenerate data, and reproducibly."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans

import predzoo.model.kmeans as kmeans_module
from predzoo.model.kmeans import batched_kmeans, cluster_means
from predzoo.testing import reference_kmeans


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


def _rows_settling_at_different_iterations(seed: int) -> torch.Tensor:
    """Rows from easy (well-separated blobs: a fixed point within a few iterations) to hard (one wide
    cloud: tens of iterations), and one of duplicates that empties clusters and re-seeds them."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for spread in (0.05, 0.3, 1.0, 3.0, 10.0, 30.0):
        blobs = torch.randn(10, 6, generator=g) * 5
        rows.append(
            blobs[torch.randint(0, 10, (400,), generator=g)] + spread * torch.randn(400, 6, generator=g)
        )
    dup = torch.zeros(400, 6)
    dup[:300] = 1.0
    dup[300:] = torch.randn(100, 6, generator=g)
    rows.append(dup)
    return torch.stack(rows)


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("iters", [3, 20, 100])
def test_rows_leaving_at_their_fixed_point_change_nothing(weighted, iters):
    """The row-by-row early exit gives bit for bit what iterating every row gives, whatever the
    iteration at which each row settles."""
    for seed in range(3):
        x = _rows_settling_at_different_iterations(seed)
        w = None
        if weighted:
            w = (torch.rand(x.shape[:2], generator=torch.Generator().manual_seed(seed)) > 0.3).float()
        fast = batched_kmeans(x, 10, iters, torch.Generator().manual_seed(seed), w)
        ref = reference_kmeans(x, 10, iters, torch.Generator().manual_seed(seed), w)
        assert torch.equal(fast.labels, ref.labels)
        assert torch.equal(fast.centres, ref.centres)
        assert torch.equal(fast.counts, ref.counts)


def test_early_exit_after_reseeding_empty_clusters(monkeypatch):
    """Few points, half of them on one spot, some of weight 0: clusters empty and are re-seeded
    mid-loop, after which a row's labels must not count as settled until they repeat under the new
    centres (without that rule, 6 of these 400 cases come out differently)."""
    reseeded = []
    update = kmeans_module._lloyd_update

    def spy(*args):
        out = update(*args)
        reseeded.append(int((~out[1]).sum()))
        return out

    monkeypatch.setattr(kmeans_module, "_lloyd_update", spy)
    for seed in range(200):
        g = torch.Generator().manual_seed(seed)
        b, k = 7, 4
        s = int(torch.randint(k, 3 * k, (1,), generator=g))
        x = torch.randn(b, s, 2, generator=g)
        x = torch.where((torch.rand(b, s, generator=g) < 0.5)[..., None], x[:, :1].expand_as(x), x)
        w = (torch.rand(b, s, generator=g) > 0.3).float()
        for weights in (None, w):
            fast = batched_kmeans(x, k, 18, torch.Generator().manual_seed(seed), weights)
            ref = reference_kmeans(x, k, 18, torch.Generator().manual_seed(seed), weights)
            assert torch.equal(fast.labels, ref.labels)
            assert torch.equal(fast.centres, ref.centres)
            assert torch.equal(fast.counts, ref.counts)
    assert sum(reseeded) > 100  # the re-seeding branch is exercised


def test_too_few_points():
    with pytest.raises(ValueError, match="at least"):
        batched_kmeans(torch.randn(1, 3, 2), 5)


def test_random_initial_centres_are_distinct_points_of_positive_weight_and_seeded():
    x = torch.randn(4, 50, 3, generator=torch.Generator().manual_seed(0))
    w = torch.ones(4, 50)
    w[:, :30] = 0.0  # only the last 20 points may be drawn
    c = kmeans_module.random_centres(x, 10, torch.Generator().manual_seed(1), w)
    again = kmeans_module.random_centres(x, 10, torch.Generator().manual_seed(1), w)
    assert torch.equal(c, again)
    for b in range(4):
        rows = [int((x[b] == c[b, j]).all(-1).nonzero()) for j in range(10)]
        assert len(set(rows)) == 10 and min(rows) >= 30
    result = batched_kmeans(x, 5, 20, torch.Generator().manual_seed(2), init="random")
    assert result.counts.sum(-1).tolist() == [50] * 4
    with pytest.raises(ValueError, match="init"):
        batched_kmeans(x, 5, 20, init="forgy")
