"""What the sampling decoders (PGP, LV-only, Traversal-only, Goals+LV) share: S samples → K modes, and
the winner-takes-all regression loss on those modes.

Loss choice. The paper (eq. 5, appendix A.6) and the public reference both apply the winner-takes-all ADE
to the K *cluster centres*, not to the raw samples. We keep that, because the centres are exactly what is
evaluated (minADE_K is computed on them), and make it well defined: the K-means assignment is computed
without gradient, then each centre is recomputed as the differentiable mean of its member samples, so the
winning mode's gradient reaches every sample of its cluster (1/n each). Empty clusters (possible when
samples coincide, e.g. Traversal-only decoding one ground-truth traversal) get probability 0 and are
excluded from the minimum instead of producing a division by zero.

Mode probabilities and order (``SamplingConfig.ranking``). The paper (§4.3) says only that the K cluster
centres are the predictions; it gives them no scores. predzoo's default, ``"size"``, is the empirical mass of
each cluster, ``probability = cluster size / S``, so a mode's probability is the share of the sampled
trajectories it summarises. Sizes tie often (S = 1000 samples in K = 10 clusters), and a tie left to
``argsort`` is ordered however the sorting kernel of that machine happens to order it, so ties are broken
by a documented rule: the tighter cluster first (smaller mean squared distance of its members to its
centre: the same mass in less space is the denser mode), then the lower cluster index. The public
reference (``cluster_and_rank`` / ``rank_clusters`` in nachiket92/PGP ``models/decoders/utils.py``)
instead ranks clusters by repeatedly merging the pair with the smallest Ward distance
``n1 n2 / (n1 + n2) · |c1 − c2|`` and giving the smaller cluster of the pair the lowest free rank; its
scores are ``(1 / rank) / Σ (1 / rank)``. That is ``ranking="ward"`` here, batched in torch (the reference
runs it per sample on the CPU, on K-means centres of every third point; here on the full centres). Either
way modes come out most likely first, and the order is a total order, so metrics and the submission keep
it as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from predzoo.model.base import Decoder
from predzoo.model.kmeans import batched_kmeans, cluster_means
from predzoo.model.layers import random_like
from predzoo.model.types import Prediction, Targets


@dataclass(frozen=True)
class SamplingConfig:
    """Options common to the decoders that cluster samples into modes."""

    #: trajectories sampled per target before clustering, in training (paper A.5: 200).
    train_samples: int = 200
    #: the same at evaluation (the paper does not say; the reference samples 1000).
    eval_samples: int = 1000
    #: K, the number of output modes.
    num_modes: int = 10
    #: Lloyd iterations of the batched K-means.
    kmeans_iters: int = 20
    #: future points per trajectory (6 s at 2 Hz).
    future_steps: int = 12
    #: hidden size of the output MLP (→128→24).
    hidden_dim: int = 128
    #: mode probabilities and order: ``"size"`` (cluster size / S, ties broken by spread, then index;
    #: predzoo's reading of the paper) or ``"ward"`` (the reference's Ward-criterion ranks, 1/rank scores).
    ranking: Literal["size", "ward"] = "size"

    def __post_init__(self) -> None:
        for name in ("train_samples", "eval_samples"):
            if getattr(self, name) < self.num_modes:
                raise ValueError(f"{name} ({getattr(self, name)}) must be >= num_modes ({self.num_modes})")


def displacement(traj: Tensor, future: Tensor) -> Tensor:
    """``(B, K)`` average displacement error of each mode ``traj`` (B, K, F, 2) to ``future`` (B, F, 2)."""
    return (traj - future[:, None]).norm(dim=-1).mean(-1)


def winner_takes_all(traj: Tensor, future: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Per-sample min-ADE over the modes allowed by ``valid`` (B, K), and the winning mode's index."""
    ade = displacement(traj, future)
    if valid is not None:
        ade = ade.masked_fill(~valid, float("inf"))
    best, index = ade.min(-1)
    return best, index


class SamplingDecoder(Decoder):
    """Base class for decoders that draw S trajectories and cluster them into K modes.

    S is ``train_samples`` in training mode and ``eval_samples`` in eval mode (:meth:`num_samples`).
    """

    def num_samples(self) -> int:
        """Samples to draw now: the training count in training mode, the evaluation count otherwise."""
        return self.config.train_samples if self.training else self.config.eval_samples

    def summarise(self, samples: Tensor, generator: torch.Generator | None = None) -> Prediction:
        """Cluster ``samples`` (B, S, F, 2) into K modes, most likely first (see ``config.ranking``)."""
        b, s, f, _ = samples.shape
        k = self.config.num_modes
        flat = samples.reshape(b, s, f * 2)
        km = batched_kmeans(flat, k, self.config.kmeans_iters, generator)
        centres, counts = cluster_means(flat, km.labels, k, km.centres)
        if getattr(self.config, "ranking", "size") == "ward":
            rank = ward_ranks(counts.detach(), centres.detach())
            order = rank.argsort(dim=-1)
            scores = 1.0 / (rank.to(centres.dtype) + 1.0)
            probs = scores / scores.sum(-1, keepdim=True)
        else:
            probs = counts / s
            order = size_order(counts.detach(), cluster_spread(flat.detach(), km.labels, centres.detach()))
        centres = centres.gather(1, order[..., None].expand(-1, -1, f * 2))
        return Prediction(
            traj=centres.view(b, k, f, 2),
            probs=probs.gather(1, order),
            samples=samples,
            aux={"mode_counts": counts.gather(1, order)},
        )

    def regression_loss(self, pred: Prediction, targets: Targets) -> Tensor:
        """Winner-takes-all ADE over the non-empty modes, averaged over the batch."""
        counts = pred.aux.get("mode_counts")
        valid = counts > 0 if counts is not None else None
        best, _ = winner_takes_all(pred.traj, targets.future, valid)
        return best.mean()

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        reg = self.regression_loss(pred, targets)
        return {"reg": reg, "total": reg}


def cluster_spread(points: Tensor, labels: Tensor, centres: Tensor) -> Tensor:
    """``(B, K)`` mean squared distance of each cluster's points (B, S, D) to its centre (B, K, D);
    +inf for an empty cluster, so that it ranks after every non-empty one of the same size."""
    b, s, d = points.shape
    k = centres.shape[1]
    sq = (points - centres.gather(1, labels[..., None].expand(b, s, d))).square().sum(-1)  # (B, S)
    total = sq.new_zeros(b, k).scatter_add_(1, labels, sq)
    n = sq.new_zeros(b, k).scatter_add_(1, labels, torch.ones_like(sq))
    return torch.where(n > 0, total / n.clamp_min(1.0), torch.full_like(total, float("inf")))


def size_order(counts: Tensor, spread: Tensor) -> Tensor:
    """``(B, K)`` cluster indices by size, largest first; equal sizes by spread, tightest first; then index.

    Two stable sorts (the secondary key first) give the lexicographic order on any device."""
    by_spread = spread.argsort(dim=-1, stable=True)
    by_size = counts.gather(1, by_spread).argsort(dim=-1, descending=True, stable=True)
    return by_spread.gather(1, by_size)


def ward_ranks(counts: Tensor, centres: Tensor) -> Tensor:
    """``(B, K)`` 0-based rank of each cluster by the reference's Ward-criterion merging (0 = most likely).

    As ``rank_clusters`` in nachiket92/PGP: K − 1 times, find the pair of live clusters with the smallest
    ``n1 n2 / (n1 + n2) · |c1 − c2|`` (first such pair in row-major order, as ``np.argmin``), give the one
    with fewer points (the first of the pair on a tie) the last free rank and merge it into the other
    (count-weighted centre). The cluster left over gets rank 0. Batched over B; a loop over K only.
    """
    b, k = counts.shape
    n = counts.to(centres.dtype).clone()
    c = centres.clone()
    alive = torch.ones(b, k, dtype=torch.bool, device=c.device)
    rank = torch.zeros(b, k, dtype=torch.long, device=c.device)
    rows = torch.arange(b, device=c.device)
    eye = torch.eye(k, dtype=torch.bool, device=c.device)
    for r in range(k - 1, 0, -1):
        dist = torch.cdist(c, c)  # (B, K, K)
        n1, n2 = n[:, None, :], n[:, :, None]
        total = n1 + n2
        wts = torch.where(total > 0, n1 * n2 / total.clamp_min(1e-12), torch.zeros_like(total))
        ward = wts * dist
        dead = eye | ~alive[:, None, :] | ~alive[:, :, None]
        ward = ward.masked_fill(dead, float("inf"))
        flat = ward.reshape(b, k * k).argmin(-1)
        c1, c2 = flat // k, flat % k
        first = n[rows, c1] <= n[rows, c2]
        gone, keep = torch.where(first, c1, c2), torch.where(first, c2, c1)
        rank[rows, gone] = r
        ng, nk = n[rows, gone], n[rows, keep]
        merged = (nk[:, None] * c[rows, keep] + ng[:, None] * c[rows, gone]) / (nk + ng).clamp_min(1e-12)[
            :, None
        ]
        c[rows, keep] = torch.where((nk + ng)[:, None] > 0, merged, c[rows, keep])
        n[rows, keep] = nk + ng
        alive[rows, gone] = False
    return rank


def latent_samples(
    batch_size: int, num_samples: int, dim: int, like: Tensor, generator: torch.Generator | None
) -> Tensor:
    """``(B, S, dim)`` draws of z ~ N(0, I) on ``like``'s device and dtype."""
    return random_like("normal", (batch_size, num_samples, dim), like, generator)
