"""What the sampling decoders (PGP, LV-only, Traversal-only, Goals+LV) share: S samples → K modes by
batched K-means, and the winner-takes-all loss on those modes.

- **Loss** (the paper's eq. 5 and the reference's): the winner-takes-all ADE of the K cluster centres,
  which are what minADE_K scores. Assignments are made without gradient and each centre is then the
  differentiable mean of its members, so the winning mode's gradient reaches every sample of its
  cluster; an empty cluster gets probability 0 and no say in the minimum.
- **Probabilities and order** (``SamplingConfig.ranking``; the paper gives the centres no scores):
  ``"size"``, the default, is each cluster's share of the S samples, ties broken by the tighter cluster
  first, then the lower index, so the order is total on every machine. ``"ward"`` is the reference's
  (nachiket92/PGP ``rank_clusters``): repeated merges of the pair of smallest Ward distance, scores
  ``(1 / rank) / Σ (1 / rank)``, batched here and on the full centres.
- **Off-lane samples** (``SamplingConfig.lane_filter_dist``, off by default, in neither the paper nor the
  reference): at evaluation a sample with a point farther than that from every lane pose of the input
  graph gets weight 0 in the K-means (keeping at least ``lane_filter_min_keep`` of a row's samples, and
  never fewer than K). The off-road modes come from samples that drift off their own traversal, not from
  averaging routes, and the lane graph is the one input that says where that happens. Training is the
  paper's either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from predzoo.errors import PluginError
from predzoo.model.base import Decoder
from predzoo.model.kmeans import KMeansResult, batched_kmeans, cluster_means
from predzoo.model.layers import random_like
from predzoo.model.types import EncoderOutput, Prediction, Targets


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
    #: how the samples are clustered: ``"full"``, k-means++ seeding on all F points (the paper says only
    #: "K-means"; predzoo's default), or ``"reference"``, the reference's ``cluster_traj``: random
    #: initial centres (K distinct samples) on four points only, the first and every quarter of the
    #: horizon (its ``0::3`` of 12: 0.5, 2, 3.5 and 5 s at 2 Hz; 0.1, 1.6, 3.1, 4.6 s for AV2's 60), so
    #: the far points, where samples spread most, do not drive the assignment. Either way a mode is the
    #: mean of its samples over all F points.
    clustering: Literal["full", "reference"] = "full"
    #: in eval mode, leave out of the K-means the samples with a point farther than this many metres
    #: from every lane pose of the input graph (``None``: cluster every sample, as the paper and the
    #: reference do). See the module docstring.
    lane_filter_dist: float | None = None
    #: with ``lane_filter_dist``: where fewer than this share of a target's samples pass, keep that many
    #: (at least ``num_modes``), the ones nearest the lanes.
    lane_filter_min_keep: float = 0.1

    def __post_init__(self) -> None:
        for name in ("train_samples", "eval_samples"):
            if getattr(self, name) < self.num_modes:
                raise ValueError(f"{name} ({getattr(self, name)}) must be >= num_modes ({self.num_modes})")
        if self.lane_filter_dist is not None and not self.lane_filter_dist > 0:
            raise ValueError(f"lane_filter_dist ({self.lane_filter_dist}) must be > 0 m, or None for off")
        if not 0 < self.lane_filter_min_keep <= 1:
            raise ValueError(f"lane_filter_min_keep ({self.lane_filter_min_keep}) must be in (0, 1]")
        if self.clustering not in ("full", "reference"):
            raise ValueError(f"clustering must be 'full' or 'reference', got {self.clustering!r}")


def nearest_members(km: KMeansResult, samples: Tensor) -> Tensor:
    """``(B, K, D)`` for each cluster, the sample (of ``samples`` (B, S, D)) whose clustered point lies
    nearest its centre (among those of positive weight): what an empty cluster shows when clustering ran
    on a subset of the points."""
    d = torch.cdist(km.centres, km.points)  # (B, K, S)
    if km.weights is not None:
        d = d.masked_fill(km.weights[:, None, :] <= 0, float("inf"))
    nearest = d.argmin(-1)
    return samples.gather(1, nearest[..., None].expand(-1, -1, samples.shape[-1]))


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

    def summarise(
        self, samples: Tensor, generator: torch.Generator | None = None, enc: EncoderOutput | None = None
    ) -> Prediction:
        """Cluster ``samples`` (B, S, F, 2) into K modes, most likely first (see ``config.ranking``).

        :param enc: the encoder output the samples were decoded from; needed only for
            ``config.lane_filter_dist`` (its lane poses), see :meth:`lane_filter`.
        """
        b, s, f, _ = samples.shape
        k = self.config.num_modes
        flat = samples.reshape(b, s, f * 2)
        keep = self.lane_filter(samples, enc)
        weights = None if keep is None else keep.to(flat.dtype)
        if getattr(self.config, "clustering", "full") == "reference":
            points = samples[:, :, :: max(1, f // 4)].reshape(b, s, -1)
            km = batched_kmeans(points, k, self.config.kmeans_iters, generator, weights, "random")
            fallback = nearest_members(km, flat)
        else:
            km = batched_kmeans(flat, k, self.config.kmeans_iters, generator, weights)
            fallback = km.centres
        centres, counts = cluster_means(flat, km.labels, k, fallback, weights)
        if getattr(self.config, "ranking", "size") == "ward":
            rank = ward_ranks(counts.detach(), centres.detach())
            order = rank.argsort(dim=-1)
            scores = 1.0 / (rank.to(centres.dtype) + 1.0)
            probs = scores / scores.sum(-1, keepdim=True)
        else:
            probs = counts / (s if weights is None else weights.sum(-1, keepdim=True))
            spread = cluster_spread(flat.detach(), km.labels, centres.detach(), weights)
            order = size_order(counts.detach(), spread)
        centres = centres.gather(1, order[..., None].expand(-1, -1, f * 2))
        # the mode (its rank) each sample went to, for analyses and plots (a filtered-out sample: the
        # mode nearest to it, which it does not count for)
        aux = {"mode_counts": counts.gather(1, order), "sample_modes": order.argsort(-1).gather(1, km.labels)}
        if keep is not None:
            aux["kept_samples"] = keep
        return Prediction(
            traj=centres.view(b, k, f, 2), probs=probs.gather(1, order), samples=samples, aux=aux
        )

    def lane_filter(self, samples: Tensor, enc: EncoderOutput | None) -> Tensor | None:
        """``(B, S)`` bool: the samples K-means keeps under ``config.lane_filter_dist`` (``None``: all).

        Off in training mode and when the option is unset. A sample passes when every point lies within
        ``lane_filter_dist`` of some lane pose (:func:`lane_distance`); a row where fewer than
        ``max(K, ceil(lane_filter_min_keep · S))`` pass keeps that many, nearest first; a row without
        lane poses keeps every sample.
        """
        c = self.config
        dist = getattr(c, "lane_filter_dist", None)
        if dist is None or self.training:
            return None
        if enc is None or enc.node_poses is None or enc.node_pose_mask is None:
            raise PluginError(
                f"decoder '{self.name}': lane_filter_dist needs the lane poses of the encoder output "
                "(EncoderOutput.node_poses / node_pose_mask)"
            )
        b, s = samples.shape[:2]
        far = lane_distance(samples, enc.node_poses, enc.node_pose_mask)  # (B, S)
        keep = far <= dist
        least = min(s, max(c.num_modes, math.ceil(c.lane_filter_min_keep * s)))
        nearest = far.argsort(dim=-1, stable=True)[:, :least]
        fallback = torch.zeros_like(keep).scatter_(1, nearest, True)
        keep = torch.where(keep.sum(-1, keepdim=True) >= least, keep, fallback)
        has_lanes = enc.node_pose_mask.reshape(b, -1).any(-1, keepdim=True)
        return keep | ~has_lanes

    def regression_loss(self, pred: Prediction, targets: Targets) -> Tensor:
        """Winner-takes-all ADE over the non-empty modes, averaged over the batch."""
        counts = pred.aux.get("mode_counts")
        valid = counts > 0 if counts is not None else None
        best, _ = winner_takes_all(pred.traj, targets.future, valid)
        return best.mean()

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        reg = self.regression_loss(pred, targets)
        return {"reg": reg, "total": reg}


def cluster_spread(points: Tensor, labels: Tensor, centres: Tensor, weights: Tensor | None = None) -> Tensor:
    """``(B, K)`` mean squared distance of each cluster's points (B, S, D) to its centre (B, K, D),
    weighted by ``weights`` (B, S) where given; +inf for an empty cluster, so that it ranks after every
    non-empty one of the same size."""
    b, s, d = points.shape
    k = centres.shape[1]
    sq = (points - centres.gather(1, labels[..., None].expand(b, s, d))).square().sum(-1)  # (B, S)
    w = torch.ones_like(sq) if weights is None else weights.to(sq.dtype)
    total = sq.new_zeros(b, k).scatter_add_(1, labels, sq * w)
    n = sq.new_zeros(b, k).scatter_add_(1, labels, w)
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


def lane_distance(samples: Tensor, poses: Tensor, pose_mask: Tensor, chunk_elems: int = 1 << 19) -> Tensor:
    """``(B, S)`` the largest distance (m) from a point of each sample to its nearest lane pose.

    :param samples: ``(B, S, F, 2)`` trajectories; :param poses: ``(B, N, L, 2)`` lane poses in the same
        frame, ``pose_mask`` ``(B, N, L)`` the real ones. A row without poses gives +inf.

    Poses are points 1 m apart (``SceneConfig.pose_spacing``), so a point on a centerline between two poses
    is up to half a spacing from both: the distance overstates the one to the centerline by at most
    ``sqrt(d² + 0.25) − d`` m. Squared distances are ``|x|² + |p|² − 2 x·p`` (one ``baddbmm`` per chunk
    of at most ``chunk_elems`` point–pose pairs, small enough to stay in cache; float32 rounding is
    ~1e-4 m at 2 m), padded poses have ``|p|² = +inf``.
    """
    b, s, f, _ = samples.shape
    flat_mask = pose_mask.reshape(b, -1)
    m = max(1, int(flat_mask.sum(-1).max()))
    order = flat_mask.to(torch.int8).argsort(dim=-1, descending=True, stable=True)[:, :m]  # real poses first
    p = poses.reshape(b, -1, 2).gather(1, order[..., None].expand(b, m, 2)).to(samples.dtype)
    p_sq = p.square().sum(-1).masked_fill(~flat_mask.gather(1, order), float("inf")).unsqueeze(1)  # (B, 1, M)
    p_t = p.transpose(1, 2)
    pts = samples.detach().reshape(b, s * f, 2)
    step = max(1, chunk_elems // (b * m))
    best = []
    for lo in range(0, s * f, step):
        x = pts[:, lo : lo + step]
        best.append(torch.baddbmm(p_sq, x, p_t, alpha=-2.0).amin(-1) + x.square().sum(-1))
    return torch.cat(best, 1).clamp_min(0.0).sqrt().view(b, s, f).amax(-1)


def latent_samples(
    batch_size: int, num_samples: int, dim: int, like: Tensor, generator: torch.Generator | None
) -> Tensor:
    """``(B, S, dim)`` draws of z ~ N(0, I) on ``like``'s device and dtype."""
    return random_like("normal", (batch_size, num_samples, dim), like, generator)
