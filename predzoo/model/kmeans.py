"""Batched K-means in torch: every batch element at once, on the samples' device, seeded.

The public reference runs scikit-learn on the CPU once per batch element (through ray); here one tensor
program clusters ``(B, S, D)`` points: k-means++ seeding drawn from a ``torch.Generator``, then a fixed
number of Lloyd iterations, stopping early only at a fixed point (when no assignment changes, so the
result is exactly that of running them all).
An emptied cluster is re-seeded at the point farthest from its centre, as scikit-learn does.

Optional per-point ``weights`` (B, S) ≥ 0 make it weighted K-means (scikit-learn's ``sample_weight``):
seeding draws ∝ w·D², centres are weighted means, counts are summed weights. A point of weight 0 is
ignored (it is still given the label of its nearest centre, but moves and counts for nothing); this is
how a decoder drops samples without changing the batch's shape (``SamplingConfig.lane_filter_dist``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from predzoo.model.layers import random_like, sample_categorical


@dataclass
class KMeansResult:
    #: (B, S) int64 cluster of each point.
    labels: Tensor
    #: (B, K, D) cluster means (a cluster left empty keeps its last centre).
    centres: Tensor
    #: (B, K) int64 points per cluster (with weights: the summed weight of its points, float).
    counts: Tensor
    #: (B, S, D) the points clustered, and their (B, S) weights (``None``: all 1).
    points: Tensor = field(repr=False, compare=False)
    weights: Tensor | None = field(default=None, repr=False, compare=False)

    @property
    def inertia(self) -> Tensor:
        """(B,) (weighted) sum of squared distances of the points to their centres; computed on demand,
        as the decoders do not need it."""
        b, s, d = self.points.shape
        sq = (self.points - self.centres.gather(1, self.labels[..., None].expand(b, s, d))) ** 2
        return sq.sum((1, 2)) if self.weights is None else (sq.sum(-1) * self.weights).sum(-1)


def _assign(xt: Tensor, x_sq: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest centre of each point and its squared distance: ``(B, S)`` labels and distances.

    :param xt: ``(B, D, S)`` the points, transposed and contiguous: the ``(B, K, S)`` score product is
        then a wide one, twice as fast on the CPU as its ``(B, S, K)`` transpose with K = 10.
    """
    # ||x||² is common to every centre, so the argmin needs only ||c||² − 2 x·c
    score = torch.baddbmm((c * c).sum(-1).unsqueeze(-1), c, xt, alpha=-2.0)  # (B, K, S)
    best, labels = score.min(1)
    return labels, best.add_(x_sq).clamp_min_(0.0)


def _means(
    x: Tensor, labels: Tensor, k: int, fallback: Tensor, weights: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Per-cluster (weighted) means (differentiable in ``x``) and counts; empty clusters take ``fallback``."""
    b, s, _ = x.shape
    member = x.new_zeros(b, k, s).scatter_(1, labels.unsqueeze(1), 1.0)  # (B, K, S) one-hot
    if weights is not None:
        member = member * weights.to(x.dtype).unsqueeze(1)
    counts = member.sum(-1)
    means = torch.bmm(member, x) / counts.clamp_min(1.0).unsqueeze(-1)
    return torch.where(counts.unsqueeze(-1) > 0, means, fallback), counts


def kmeans_plusplus(
    x: Tensor, k: int, generator: torch.Generator | None = None, weights: Tensor | None = None
) -> Tensor:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii, 2007; scikit-learn's variant): ``(B, K, D)``.

    Each new centre is the best of ``2 + ln K`` candidates drawn with probability ∝ D(x)², the one that
    lowers the potential most, which avoids most of plain k-means++'s bad seeds. With ``weights`` (B, S)
    the first centre is drawn ∝ w and the candidates ∝ w·D², and the potential is Σ w·D², so a point of
    weight 0 is never a centre (unless a row has no weight at all: then it is plain k-means++).
    """
    return _seed(x, x.transpose(1, 2).contiguous(), (x * x).sum(-1), k, generator, weights)


def random_centres(
    x: Tensor, k: int, generator: torch.Generator | None = None, weights: Tensor | None = None
) -> Tensor:
    """``(B, K, D)`` K distinct points per row drawn uniformly (among those of positive weight, while a
    row has K of them), scikit-learn's ``init="random"``."""
    b, s, _ = x.shape
    keys = random_like("uniform", (b, s), x, generator)
    if weights is not None:
        keys = torch.where(weights > 0, keys, keys - 2.0)  # zero weight: drawn last
    chosen = keys.topk(k, dim=-1).indices
    return x.gather(1, chosen[..., None].expand(-1, -1, x.shape[-1]))


def _initial_centres(
    x: Tensor,
    xt: Tensor,
    x_sq: Tensor,
    k: int,
    generator: torch.Generator | None,
    weights: Tensor | None,
    init: str,
) -> Tensor:
    """The starting centres of :func:`batched_kmeans` by ``init``."""
    if init == "random":
        return random_centres(x, k, generator, weights)
    if init != "k-means++":
        raise ValueError(f"batched_kmeans: init must be 'k-means++' or 'random', got {init!r}")
    return _seed(x, xt, x_sq, k, generator, weights)


def _seed(
    x: Tensor, xt: Tensor, x_sq: Tensor, k: int, generator: torch.Generator | None, weights: Tensor | None
) -> Tensor:
    """:func:`kmeans_plusplus` given the transposed points ``xt`` (B, D, S) and their squared norms."""
    b, s, _ = x.shape
    w = torch.ones(b, s, dtype=x.dtype, device=x.device) if weights is None else weights.to(x.dtype)
    w = torch.where(w.sum(-1, keepdim=True) > 0, w, torch.ones_like(w))
    trials = 2 + int(math.log(k))
    rows = torch.arange(b, device=x.device)

    def sq_dist(c: Tensor) -> Tensor:  # (B, L, S) squared distances to L centres per batch element
        d = torch.baddbmm(x_sq.unsqueeze(1), c, xt, alpha=-2.0)
        return d.add_((c * c).sum(-1, keepdim=True)).clamp_min_(0.0)

    first = sample_categorical(w, generator=generator)
    centres = [x[rows, first]]
    best = sq_dist(centres[0][:, None]).squeeze(1)  # (B, S)
    for _ in range(1, k):
        # all-duplicate data leaves no mass: fall back to a draw ∝ w
        mass = best * w
        mass = torch.where(mass.sum(-1, keepdim=True) > 0, mass, w)
        cand = sample_categorical(mass, trials, generator)  # (B, L)
        cand_x = x[rows[:, None], cand]  # (B, L, D)
        new_best = torch.minimum(best.unsqueeze(1), sq_dist(cand_x))  # (B, L, S)
        pick = (new_best * w.unsqueeze(1)).sum(-1).argmin(-1)  # (B,)
        centres.append(cand_x[rows, pick])
        best = new_best[rows, pick]
    return torch.stack(centres, 1)


@torch.no_grad()
def batched_kmeans(
    x: Tensor,
    k: int,
    iters: int = 20,
    generator: torch.Generator | None = None,
    weights: Tensor | None = None,
    init: str = "k-means++",
) -> KMeansResult:
    """Cluster each batch element's points into ``k`` groups.

    A row whose assignment stops changing is at a fixed point (the same labels give the same means, which
    give the same labels), so it leaves the loop and the remaining iterations run on the rows still
    moving only: the result is that of iterating every row ``iters`` times (:func:`predzoo.testing.reference_kmeans`,
    the reference ``tests/model/test_kmeans.py`` holds it to), at a fraction of the cost when rows settle
    at different iterations (at S = 1000 a trained PGP's rows settle between iterations 4 and 40). Bit for bit on the CPU, where a batched matrix product gives each row the same digits
    whatever the batch size; cuBLAS may pick another kernel for the smaller batch, so on a GPU a
    near-tie label can differ (still a valid Lloyd iteration).

    :param x: ``(B, S, D)`` points (detached internally; gradients are for the caller's own means).
    :param k: number of clusters; must not exceed ``S``.
    :param iters: at most this many Lloyd iterations after k-means++ seeding.
    :param generator: source of the seeding draws, for reproducible clusters.
    :param weights: ``(B, S)`` non-negative point weights (``None``: all 1); see the module docstring.
        A row needs at least ``k`` points of positive weight for ``k`` non-empty clusters.
    :param init: ``"k-means++"`` (:func:`kmeans_plusplus`) or ``"random"`` (:func:`random_centres`,
        scikit-learn's ``init="random"``, which the reference uses).
    """
    x, w = _checked(x, k, weights)
    b = x.shape[0]
    x_sq, xt = (x * x).sum(-1), x.transpose(1, 2).contiguous()
    centres = _initial_centres(x, xt, x_sq, k, generator, w, init)
    done = centres.clone()  # final centres, filled in as rows settle
    rows = torch.arange(b, device=x.device)  # the rows still iterating
    xs, xts, xs_sq, ws, cs = x, xt, x_sq, w, centres
    previous: Tensor | None = None
    comparable = torch.zeros(b, dtype=torch.bool, device=x.device)  # previous labels are from these centres
    for _ in range(iters):
        labels, dist = _assign(xts, xs_sq, cs)
        if previous is not None:
            settled = comparable & (labels == previous).all(-1)
            n_settled = int(settled.sum())
            if n_settled == len(rows):
                break
            # drop settled rows once they are a quarter of those left (copying the rest costs a pass);
            # until then they iterate on, at their fixed point
            if 4 * n_settled >= len(rows):
                done[rows[settled]] = cs[settled]
                going = ~settled
                rows, xs, xts, xs_sq, cs = rows[going], xs[going], xts[going], xs_sq[going], cs[going]
                ws = None if ws is None else ws[going]
                labels, dist = labels[going], dist[going]
        cs, comparable = _lloyd_update(xs, labels, dist, k, cs, ws)
        previous = labels
    done[rows] = cs
    return _result(x, xt, x_sq, done, k, w)


def _checked(x: Tensor, k: int, weights: Tensor | None) -> tuple[Tensor, Tensor | None]:
    if k > x.shape[1]:
        raise ValueError(f"batched_kmeans: k={k} clusters need at least as many points, got {x.shape[1]}")
    return x.detach(), None if weights is None else weights.detach().to(x.dtype)


def _lloyd_update(
    x: Tensor, labels: Tensor, dist: Tensor, k: int, centres: Tensor, w: Tensor | None
) -> tuple[Tensor, Tensor]:
    """One Lloyd update from ``labels``: the new centres, and which rows kept every cluster (so that
    their next labels can be compared with these).

    An emptied cluster is re-seeded at one of the points farthest from their centres (scikit-learn's
    rule); such a row is not comparable at the next iteration.
    """
    rows = torch.arange(x.shape[0], device=x.device)
    centres, counts = _means(x, labels, k, centres, w)
    empty = counts == 0
    reseeded = empty.any(-1)
    if bool(reseeded.any()):  # rare: re-seed each empty cluster at one of the points farthest from theirs
        far = (dist if w is None else dist.masked_fill(w <= 0, -1.0)).topk(k, dim=-1).indices  # (B, K)
        rank = (empty.long().cumsum(-1) - 1).clamp_min(0)
        centres = torch.where(empty.unsqueeze(-1), x[rows[:, None], far.gather(-1, rank)], centres)
    return centres, ~reseeded


def _result(x: Tensor, xt: Tensor, x_sq: Tensor, centres: Tensor, k: int, w: Tensor | None) -> KMeansResult:
    """Labels, means and counts of a final assignment to ``centres``."""
    labels, _ = _assign(xt, x_sq, centres)
    centres, counts = _means(x, labels, k, centres, w)
    return KMeansResult(
        labels=labels, centres=centres, counts=counts.long() if w is None else counts, points=x, weights=w
    )


def cluster_means(
    samples: Tensor, labels: Tensor, k: int, fallback: Tensor, weights: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Differentiable (weighted) means of ``samples`` (B, S, D) per cluster; empty clusters take
    ``fallback``."""
    return _means(samples, labels, k, fallback.to(samples.dtype), weights)
