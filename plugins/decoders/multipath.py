"""MultiPath: a fixed set of anchor trajectories, scored and refined per agent (Chai et al., CoRL 2019,
"MultiPath: Multiple Probabilistic Anchor Trajectory Hypotheses").

Before training, K-means over the training futures (flattened to F·2 values, squared Euclidean distance
summed over steps, as in the paper) gives ``num_anchors`` anchor trajectories, kept as the buffer
``anchors`` so that checkpoints carry them. The head then predicts, for every anchor, a logit and per
step a Gaussian over the position: its mean is the anchor plus a regressed offset, its scale a diagonal
standard deviation per coordinate. Training is the paper's hard-assignment mixture likelihood: the anchor
closest to the ground truth (smallest mean L2 distance over steps) is the target of a cross-entropy
over the anchor logits, and the ground truth's negative log-likelihood under that anchor's per-step
Gaussians, summed over steps and averaged over the batch, is the regression term.

Chosen differently from the paper, and why:

* Context: the paper reads its features off a top-down CNN of the rendered scene at the agent's location;
  here, like MTP in this toolkit, multi-head attention with the query from h_motion pools the graph
  encoder's node encodings into C, and one hidden layer on [h_motion, C] feeds the heads, so the heads are
  compared on the same encoder.
* Covariance: diagonal (log σx, log σy per step, the only option) instead of the paper's full 2×2
  covariance: in the agent frame x/y are across/along the heading, the axes along which the spread
  mostly differs, and a diagonal needs no positive-definiteness care, so it is stable to train. log σ is
  clamped to [``log_sigma_min``, ``log_sigma_max``] (about 10 cm to 20 m by default) so that a near-exact
  early step cannot drive the likelihood to infinity, nor a far-off one hide behind a huge σ.
* Assignment: the closest anchor is picked by mean per-step L2 distance (what minADE measures); the paper
  takes the L2 norm of the whole sequence, the distance K-means clusters by. They usually pick the same
  anchor, and a tie goes to the lower index, i.e. the more common anchor.
* Anchors: 64 by default, the paper's order of magnitude, but few enough that each cluster still holds
  many futures of a nuScenes-sized training split. Anchors are sorted by cluster size (most common
  first) so their index means something when inspected; the order changes nothing else.
* Output: metrics score K = ``num_modes`` (10) modes, so only the 10 most likely anchors are reported
  (trajectory = anchor + mean offset), with their probabilities renormalised over those 10 (a softmax
  of their logits); the paper reports the full mixture. ``aux`` keeps every anchor's logit, mean and
  log σ, which is what the loss needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from predzoo import Decoder, EncoderDims, EncoderOutput, Prediction, Targets, hookimpl
from predzoo.errors import PluginError
from predzoo.model.kmeans import batched_kmeans
from predzoo.model.layers import AttentionPool, ConcatLinear
from predzoo.model.sampling_decoder import displacement

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class MultiPathConfig:
    #: anchor trajectories fitted by K-means before training.
    num_anchors: int = 64
    #: modes reported to the metrics: the most likely anchors.
    num_modes: int = 10
    future_steps: int = 12
    embed_dim: int = 128
    num_heads: int = 32
    #: hidden layer between [h_motion, C] and the output heads.
    hidden_dim: int = 128
    #: weight of the anchor cross-entropy against the Gaussian NLL.
    cls_weight: float = 1.0
    #: bounds of the predicted per-step log standard deviation (metres, natural log).
    log_sigma_min: float = -2.3
    log_sigma_max: float = 3.0
    #: Lloyd iterations after k-means++ seeding (it stops early at a fixed point).
    kmeans_iters: int = 100


class MultiPathDecoder(Decoder):
    """Anchor logits + per-anchor Gaussian offsets from one global attention context."""

    name = "multipath"
    Config = MultiPathConfig
    learns_priors = True

    anchors: Tensor

    def __init__(self, config: MultiPathConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        if not 0 < c.num_modes <= c.num_anchors:
            raise PluginError(
                f"decoder 'multipath': num_modes ({c.num_modes}) must be between 1 and num_anchors "
                f"({c.num_anchors}): the modes are the most likely anchors"
            )
        if c.log_sigma_min >= c.log_sigma_max:
            raise PluginError(
                f"decoder 'multipath': log_sigma_min ({c.log_sigma_min}) must be below "
                f"log_sigma_max ({c.log_sigma_max})"
            )
        self.attention = AttentionPool(d.motion, d.node, c.embed_dim, c.num_heads)
        self.hidden = ConcatLinear([d.motion, c.embed_dim], c.hidden_dim)
        self.logit_head = nn.Linear(c.hidden_dim, c.num_anchors)
        self.offset_head = nn.Linear(c.hidden_dim, c.num_anchors * c.future_steps * 2)
        self.scale_head = nn.Linear(c.hidden_dim, c.num_anchors * c.future_steps * 2)
        # zeros until fitted: every anchor is the origin, so an unfitted head still runs (its offsets
        # alone are the trajectories)
        self.register_buffer("anchors", torch.zeros(c.num_anchors, c.future_steps, 2))

    def fit_priors(self, futures: np.ndarray, *, seed: int) -> dict[str, np.ndarray]:
        """K-means anchors of the training futures, seeded by ``seed``, most populated first."""
        c = self.config
        x = np.asarray(futures, dtype=np.float32)
        if x.ndim != 3 or x.shape[1:] != (c.future_steps, 2):
            raise ValueError(
                f"multipath: expected futures of shape (N, {c.future_steps}, 2), got {tuple(x.shape)}"
            )
        n = x.shape[0]
        if n < c.num_anchors:
            raise ValueError(
                f"multipath: {c.num_anchors} anchors need at least as many training futures, got {n}; "
                "lower num_anchors or train on more targets"
            )
        if not np.isfinite(x).all():
            raise ValueError("multipath: the training futures hold non-finite values")
        points = torch.from_numpy(x.reshape(1, n, c.future_steps * 2).copy())
        km = batched_kmeans(
            points, c.num_anchors, iters=c.kmeans_iters, generator=torch.Generator().manual_seed(seed)
        )
        order = km.counts[0].argsort(descending=True, stable=True)
        anchors = km.centres[0, order].reshape(c.num_anchors, c.future_steps, 2)
        return {"anchors": anchors.numpy().astype(np.float32)}

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        """Every anchor's logit and Gaussians (in ``aux``); the ``num_modes`` most likely as the modes.

        ``probs`` is the softmax over the reported anchors' logits only, i.e. the full mixture's weights
        renormalised over those modes, so that they sum to 1 as the metrics expect. Nothing is sampled:
        ``generator`` and ``targets`` are unused.
        """
        c = self.config
        b, a, f = enc.batch_size, c.num_anchors, c.future_steps
        context = self.attention(enc.motion, enc.nodes, enc.node_mask)
        h = F.leaky_relu(self.hidden(enc.motion, context))
        logits = self.logit_head(h)  # (B, A)
        means = self.anchors + self.offset_head(h).view(b, a, f, 2)
        log_sigma = self.scale_head(h).view(b, a, f, 2).clamp(c.log_sigma_min, c.log_sigma_max)
        # stable: anchors with tied logits keep their (cluster-size) order, so the output is reproducible
        top = logits.argsort(dim=-1, descending=True, stable=True)[:, : c.num_modes]
        traj = means.gather(1, top[:, :, None, None].expand(b, c.num_modes, f, 2))
        probs = logits.gather(1, top).softmax(-1)
        return Prediction(
            traj=traj, probs=probs, aux={"logits": logits, "means": means, "log_sigma": log_sigma}
        )

    def closest_anchor(self, future: Tensor) -> Tensor:
        """``(B,)`` index of the anchor nearest each ground truth ``future`` (B, F, 2) by mean L2 over
        steps: the hard assignment the loss trains, fixed by the data rather than by the predictions."""
        b = future.shape[0]
        return displacement(self.anchors.expand(b, -1, -1, -1), future).argmin(-1)

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        """The paper's hard-assignment mixture NLL: ``cls`` teaches which anchor fits, ``nll`` refines only
        that anchor (so the others keep their own modes); ``ade`` is that anchor's ADE, for the logs only."""
        future = targets.future
        b, f = future.shape[0], future.shape[1]
        best = self.closest_anchor(future)
        index = best[:, None, None, None].expand(b, 1, f, 2)
        mean = pred.aux["means"].gather(1, index).squeeze(1)  # (B, F, 2)
        log_sigma = pred.aux["log_sigma"].gather(1, index).squeeze(1)
        z = (future - mean) * torch.exp(-log_sigma)
        nll = (0.5 * z.square() + log_sigma + 0.5 * _LOG_2PI).sum((1, 2)).mean()
        cls = F.cross_entropy(pred.aux["logits"], best)
        ade = (mean - future).norm(dim=-1).mean().detach()  # for the logs: the assigned anchor's ADE
        return {"nll": nll, "cls": cls, "ade": ade, "total": nll + self.config.cls_weight * cls}


@hookimpl
def predzoo_register_decoders() -> list[type[MultiPathDecoder]]:
    return [MultiPathDecoder]
