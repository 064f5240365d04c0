"""What the sampling decoders (PGP, LV-only, Traversal-only, Goals+LV) share: S samples → K modes, and
the winner-takes-all regression loss on those modes.

Loss choice. The paper (eq. 5, appendix A.6) and the public reference both apply the winner-takes-all ADE
to the K *cluster centres*, not to the raw samples. We keep that, because the centres are exactly what is
evaluated (minADE_K is computed on them), and make it well defined: the K-means assignment is computed
without gradient, then each centre is recomputed as the differentiable mean of its member samples, so the
winning mode's gradient reaches every sample of its cluster (1/n each). Empty clusters (possible when
samples coincide, e.g. Traversal-only decoding one ground-truth traversal) get probability 0 and are
excluded from the minimum instead of producing a division by zero. Mode probabilities are cluster sizes
divided by S (the reference instead ranks clusters with Ward's criterion on the CPU).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from predzoo.model.base import Decoder
from predzoo.model.kmeans import batched_kmeans, cluster_means
from predzoo.model.layers import random_like
from predzoo.model.types import Prediction, Targets


@dataclass(frozen=True)
class SamplingConfig:
    """Options common to the decoders that cluster samples into modes."""

    #: trajectories sampled per target before clustering.
    num_samples: int = 1000
    #: K, the number of output modes.
    num_modes: int = 10
    #: Lloyd iterations of the batched K-means.
    kmeans_iters: int = 20
    #: future points per trajectory (6 s at 2 Hz).
    future_steps: int = 12
    #: hidden size of the output MLP (→128→24).
    hidden_dim: int = 128

    def __post_init__(self) -> None:
        if self.num_samples < self.num_modes:
            raise ValueError(f"num_samples ({self.num_samples}) must be >= num_modes ({self.num_modes})")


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
    """Base class for decoders that draw ``num_samples`` trajectories and cluster them into K modes."""

    def summarise(self, samples: Tensor, generator: torch.Generator | None = None) -> Prediction:
        """Cluster ``samples`` (B, S, F, 2) into K modes sorted by probability (= cluster size / S)."""
        b, s, f, _ = samples.shape
        k = self.config.num_modes
        flat = samples.reshape(b, s, f * 2)
        km = batched_kmeans(flat, k, self.config.kmeans_iters, generator)
        centres, counts = cluster_means(flat, km.labels, k, km.centres)
        probs = counts / s
        order = probs.argsort(dim=-1, descending=True, stable=True)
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


def latent_samples(
    batch_size: int, num_samples: int, dim: int, like: Tensor, generator: torch.Generator | None
) -> Tensor:
    """``(B, S, dim)`` draws of z ~ N(0, I) on ``like``'s device and dtype."""
    return random_like("normal", (batch_size, num_samples, dim), like, generator)
