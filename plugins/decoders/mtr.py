"""MTR: the Motion Transformer decoder (Shi, Jiang, Dai & Schiele, NeurIPS 2022, "Motion Transformer with
Global Intention Localization and Local Movement Refinement").

Global intention localisation: ``num_queries`` intention points, the K-means centres of the training
futures' endpoints (fitted once before training, :meth:`MTRDecoder.fit_priors`), each own a motion query
pair: a static intention query (an MLP of the point's sine code) and a dynamic search query (an MLP of
the sine code of the query's current predicted endpoint, refined after every layer). Local movement
refinement: ``num_layers`` transformer layers, each self-attention among the queries, cross-attention to
the context and a feed-forward block, and each followed by its own GMM head: per query, per-step means,
log-sigmas and a correlation (a bivariate Gaussian per step) and a score. The context a query attends to
is the target's h_motion as one token plus its *local map collection*: the ``num_local_nodes`` lane
nodes (position: the mean of a node's real poses) nearest to the query's current predicted trajectory
(in the first layer, its intention point). Loss, on every layer and averaged over the layers: the
positive query is the one whose intention point lies nearest the ground-truth endpoint; the Gaussian NLL
of the ground truth under its per-step Gaussians (summed over steps) plus ``cls_weight`` × the
cross-entropy of the scores to it (plus ``reg_weight`` × its ADE, off by default). Output, from the last
layer: non-maximum suppression over the endpoints (by score, a query whose endpoint lies within
``nms_dist`` of a kept one is dropped; if fewer than K survive, the best dropped ones fill up), the K
modes sorted by score, probabilities the softmax of the kept scores (renormalised over the K).

Scaled down or chosen differently from the paper, and why:

- **Size:** 3 layers of width 128 (FFN 256, 8 heads) instead of 6 of width 512: the shared PGP encoder
  gives 32-dimensional encodings, nuScenes is small, and a training step must stay within a few MTP
  steps on a CPU (the per-query linear layers are most of the cost). The local map collection keeps 16
  lane nodes instead of 128 polylines: a PGP lane node is a long stretch of lane (up to 20 poses 1 m
  apart), and a graph has only ~100–300 of them.
- **Context:** the paper's encoder keeps agent and map tokens apart; predzoo's shared encoder folds the
  agents into the node encodings, so the agent cross-attention is one token (h_motion, at the origin)
  that competes with the local lane nodes in one cross-attention, and the query content starts as a
  projection of h_motion (the paper concatenates the target's feature into every layer's query instead).
- **Regression:** with ``regress_offsets`` (default) a query regresses its means as offsets from the
  straight line from the origin to its intention point, so the 64 queries fan out over the intention
  points from the first step (the paper regresses absolute positions). Dense future prediction of the
  other agents, the velocity loss and dropout are left out (no agent tokens; deterministic training).
  Each layer's regression and score share one hidden layer (the paper has two MLPs).
- **Collection distance:** after the first layer a node's distance is its smallest to the predicted
  trajectory's points at every quarter of the horizon (the paper uses every point): close to the same
  ranking, at a third of the cost.
- **Loss over layers:** the mean of the layers' losses, so its scale does not change with
  ``num_layers``.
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
from predzoo.model.layers import masked_softmax
from predzoo.model.sampling_decoder import displacement

#: MTR's bounds on the GMM's log-sigmas (σ from 0.2 m to e⁵ ≈ 148 m) and correlations.
LOG_SIGMA_RANGE = (math.log(0.2), 5.0)
MAX_RHO = 0.5
#: :class:`LocalCrossAttention` forms dense scores for graphs up to this many tokens per picked token.
DENSE_RATIO = 24


@dataclass(frozen=True)
class MTRConfig:
    #: K, the output modes (after NMS).
    num_modes: int = 10
    future_steps: int = 12
    #: intention points, i.e. motion queries (paper: 64).
    num_queries: int = 64
    #: transformer width (paper: 512).
    d_model: int = 128
    num_heads: int = 8
    #: hidden size of each layer's feed-forward block.
    ffn_dim: int = 256
    #: decoder layers, each with its own GMM head and loss (paper: 6).
    num_layers: int = 3
    #: M, the lane nodes each query collects around its predicted trajectory (paper: 128 polylines).
    num_local_nodes: int = 16
    #: metres between kept endpoints in the output NMS (paper: 2.5 m).
    nms_dist: float = 2.5
    cls_weight: float = 1.0
    #: weight of the positive query's ADE, added to the NLL (0: the paper's GMM loss only).
    reg_weight: float = 0.0
    #: regress means as offsets from the line origin → intention point (see the module docstring).
    regress_offsets: bool = True
    #: Lloyd iterations of the intention-point K-means (it stops earlier at a fixed point).
    kmeans_iters: int = 100

    def __post_init__(self) -> None:
        if not 1 <= self.num_modes <= self.num_queries:
            raise ValueError(f"num_modes ({self.num_modes}) must be in [1, num_queries={self.num_queries}]")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        for name in ("future_steps", "num_layers", "ffn_dim", "kmeans_iters"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} ({getattr(self, name)}) must be >= 1")
        if self.num_local_nodes < 0:
            raise ValueError(f"num_local_nodes ({self.num_local_nodes}) must be >= 0")
        if self.nms_dist < 0:
            raise ValueError(f"nms_dist ({self.nms_dist}) must be >= 0 m")


def default_intention_points(num: int, radius: float = 1.0) -> Tensor:
    """``(num, 2)`` a fixed sunflower spiral within ``radius`` m: what the queries stand on before the
    K-means is fitted, distinct points so that the queries differ and every output is finite."""
    i = torch.arange(num, dtype=torch.float64)
    r = radius * torch.sqrt((i + 0.5) / num)
    theta = i * math.pi * (3.0 - math.sqrt(5.0))
    return torch.stack([r * theta.cos(), r * theta.sin()], -1).float()


def nearest_query(points: Tensor, endpoints: Tensor) -> Tensor:
    """``(B,)`` the positive query of each target: the intention point (Q, 2) nearest its ground-truth
    endpoint (B, 2); ties go to the lower index."""
    return (endpoints[:, None, :] - points[None]).square().sum(-1).argmin(-1)


def node_centres(poses: Tensor, pose_mask: Tensor) -> Tensor:
    """``(B, N, 2)`` mean of each node's real poses (B, N, L, 2); zero for a node without any."""
    w = pose_mask.to(poses.dtype).unsqueeze(-1)
    return (poses * w).sum(2) / w.sum(2).clamp_min(1.0)


def local_nodes(centres: Tensor, node_mask: Tensor, path: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """MTR's local map collection: each query's ``m`` real nodes nearest to its path.

    :param centres: ``(B, N, 2)`` node positions; :param node_mask: ``(B, N)`` the real nodes.
    :param path: ``(B, Q, P, 2)`` points of each query's current trajectory (or its intention point).
    :returns: ``(B, Q, m')`` node indices and a bool mask of the real ones, ``m' = min(m, N)``; a graph
        with fewer than ``m'`` real nodes pads with masked entries.
    """
    b, q, p, _ = path.shape
    k = min(m, centres.shape[1])
    if k == 0:
        empty = torch.zeros(b, q, 0, dtype=torch.long, device=path.device)
        return empty, empty.bool()
    with torch.no_grad():
        dist = torch.cdist(path.reshape(b, q * p, 2), centres).view(b, q, p, -1).amin(2)  # (B, Q, N)
        dist = dist.masked_fill(~node_mask[:, None, :], float("inf"))
        near, index = dist.topk(k, dim=-1, largest=False)
    return index, torch.isfinite(near)


def nms_select(endpoints: Tensor, logits: Tensor, k: int, dist: float) -> Tensor:
    """``(B, K)`` query indices of the output modes, highest score first.

    Greedy NMS in score order: a query is kept unless its endpoint lies within ``dist`` of an already
    kept one, until K are kept; rows with fewer survivors fill up with the best suppressed queries.

    :param endpoints: ``(B, Q, 2)``; :param logits: ``(B, Q)`` scores.
    """
    b, q = logits.shape
    with torch.no_grad():
        order = logits.argsort(dim=-1, descending=True, stable=True)
        ends = endpoints.gather(1, order[..., None].expand(b, q, 2))
        close = (ends[:, :, None] - ends[:, None]).norm(dim=-1) <= dist  # (B, Q, Q), in score order
        kept = torch.zeros(b, q, dtype=torch.bool, device=logits.device)
        count = torch.zeros(b, dtype=torch.long, device=logits.device)
        for i in range(q):
            free = ~(close[:, i, :i] & kept[:, :i]).any(-1) & (count < k)
            kept[:, i] = free
            count += free.long()
        # kept ones first, then the suppressed, each in score order; the K first are the modes
        rank = (~kept).to(torch.uint8).argsort(dim=-1, stable=True)[:, :k]
        chosen = order.gather(1, rank)
        # a filled-in suppressed query can outscore a kept one: sort the K by score again
        resort = logits.gather(1, chosen).argsort(dim=-1, descending=True, stable=True)
        return chosen.gather(1, resort)


def bivariate_nll(x: Tensor, mean: Tensor, log_sigma: Tensor, rho: Tensor) -> Tensor:
    """``(...)`` negative log-density of points ``x`` (..., 2) under bivariate Gaussians."""
    z = (x - mean) / log_sigma.exp()
    zx, zy = z.unbind(-1)
    one_minus = 1.0 - rho.square()
    quad = (zx.square() + zy.square() - 2.0 * rho * zx * zy) / (2.0 * one_minus)
    return math.log(2.0 * math.pi) + log_sigma.sum(-1) + 0.5 * one_minus.log() + quad


class PointEmbedding(nn.Module):
    """Sine/cosine code of (x, y) at fixed wavelengths from 1 m to 200 m, then an MLP.

    Why fixed wavelengths in metres: intention points, endpoints and lane nodes lie up to ~100 m from
    the target, and nearby points must get distinguishable codes at metre scale."""

    def __init__(self, dim: int, num_freqs: int = 16) -> None:
        super().__init__()
        wavelengths = torch.logspace(0.0, math.log10(200.0), num_freqs)
        self.register_buffer("freqs", 2 * math.pi / wavelengths, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(4 * num_freqs, dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, xy: Tensor) -> Tensor:
        angles = xy.unsqueeze(-1) * self.freqs  # (..., 2, num_freqs)
        return self.mlp(torch.cat([angles.sin(), angles.cos()], -1).flatten(-2))


class LocalCrossAttention(nn.Module):
    """Multi-head attention of every query over its own few tokens, picked by index.

    Keys and values are projected once per token (h_motion and the lane nodes), not once per (query,
    token) pair. Two exact ways to the same result, picked by the number of tokens T against the M a
    query sees (measured on one CPU thread): for graphs up to :data:`DENSE_RATIO` × M tokens, the scores
    of every query with every token are one matrix product, the M picked ones are gathered, softmaxed
    and scattered back for a second product with the values (a few small ops instead of a large gather);
    for larger graphs the picked keys and values are gathered row by row (cost independent of T).
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def forward(
        self, query: Tensor, tokens: Tensor, token_pos: Tensor, index: Tensor, mask: Tensor
    ) -> Tensor:
        """:param query: ``(B, Q, D)``; :param tokens: ``(B, T, D)`` contents and ``token_pos`` their
        position codes; :param index: ``(B, Q, M)`` the tokens each query sees, ``mask`` the real ones
        (distinct indices within a row). A query with no real token gets zeros (before the output
        projection)."""
        b, q, m = index.shape
        t = tokens.shape[1]
        h, d = self.num_heads, self.head_dim
        qh = self.q_proj(query).view(b, q, h, d).transpose(1, 2)  # (B, H, Q, d)
        keys = self.k_proj(tokens + token_pos).view(b, t, h, d).transpose(1, 2)  # (B, H, T, d)
        values = self.v_proj(tokens).view(b, t, h, d).transpose(1, 2)
        pick = index[:, None].expand(b, h, q, m)
        if t <= DENSE_RATIO * m:
            scores = (qh @ keys.transpose(-1, -2)).gather(-1, pick) / math.sqrt(d)  # (B, H, Q, M)
            weights = masked_softmax(scores, mask[:, None].expand_as(scores))
            ctx = weights.new_zeros(b, h, q, t).scatter_add(-1, pick, weights) @ values  # (B, H, Q, d)
        else:
            flat = (index + t * torch.arange(b, device=index.device)[:, None, None]).reshape(-1)
            keys = keys.transpose(1, 2).reshape(b * t, h, d).index_select(0, flat).view(b, q, m, h, d)
            values = values.transpose(1, 2).reshape(b * t, h, d).index_select(0, flat).view(b, q, m, h, d)
            scores = (keys * qh.transpose(1, 2).unsqueeze(2)).sum(-1) / math.sqrt(d)  # (B, Q, M, H)
            weights = masked_softmax(scores, mask.unsqueeze(-1).expand_as(scores), dim=2)
            ctx = (weights.unsqueeze(-1) * values).sum(2).transpose(1, 2)  # (B, H, Q, d)
        return self.out_proj(ctx.transpose(1, 2).reshape(b, q, h * d))


class MTRLayer(nn.Module):
    """Self-attention among the queries, local cross-attention to the context, FFN (post-norm)."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.cross_attn = LocalCrossAttention(dim, num_heads)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))

    def forward(
        self, content: Tensor, pos: Tensor, tokens: Tensor, token_pos: Tensor, index: Tensor, mask: Tensor
    ) -> Tensor:
        qk = content + pos
        x = self.norms[0](content + self.self_attn(qk, qk, content, need_weights=False)[0])
        x = self.norms[1](x + self.cross_attn(x + pos, tokens, token_pos, index, mask))
        return self.norms[2](x + self.ffn(x))


class GMMHead(nn.Module):
    """Per query: F bivariate Gaussians (mean, log-sigmas, correlation) and a score, from one shared
    hidden layer (the paper has separate regression and score MLPs; sharing saves a third of the
    head's cost)."""

    def __init__(self, dim: int, future_steps: int) -> None:
        super().__init__()
        self.future_steps = future_steps
        self.hidden = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, future_steps * 5 + 1)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(B, Q, F, 2)`` means, ``(B, Q, F, 2)`` log-sigmas, ``(B, Q, F)`` rho, ``(B, Q)`` logits."""
        out = self.out(F.relu(self.hidden(x)))
        raw = out[..., :-1].unflatten(-1, (self.future_steps, 5))
        log_sigma = raw[..., 2:4].clamp(*LOG_SIGMA_RANGE)
        rho = MAX_RHO * torch.tanh(raw[..., 4])
        return raw[..., :2], log_sigma, rho, out[..., -1]


class MTRDecoder(Decoder):
    """Intention-point queries refined by local map attention; GMM heads on every layer; NMS to K."""

    name = "mtr"
    Config = MTRConfig
    learns_priors = True

    def __init__(self, config: MTRConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        self.register_buffer("intention_points", default_intention_points(c.num_queries))
        self.intention_embed = PointEmbedding(c.d_model)
        self.search_embed = PointEmbedding(c.d_model)
        self.token_pos_embed = PointEmbedding(c.d_model)
        self.motion_proj = nn.Linear(d.motion, c.d_model)
        self.agent_proj = nn.Linear(d.motion, c.d_model)
        self.node_proj = nn.Linear(d.node, c.d_model)
        self.layers = nn.ModuleList(MTRLayer(c.d_model, c.num_heads, c.ffn_dim) for _ in range(c.num_layers))
        self.heads = nn.ModuleList(GMMHead(c.d_model, c.future_steps) for _ in range(c.num_layers))
        ramp = torch.arange(1, c.future_steps + 1, dtype=torch.float32) / c.future_steps
        self.register_buffer("ramp", ramp, persistent=False)
        # after the first layer, the trajectory points that a query's local nodes are collected around
        stride = max(1, c.future_steps // 4)
        self.register_buffer(
            "search_steps", torch.arange(c.future_steps - 1, -1, -stride).flip(0), persistent=False
        )

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        c = self.config
        if enc.node_poses is None or enc.node_pose_mask is None:
            raise PluginError(
                "decoder 'mtr': the local map collection needs the lane poses of the encoder output "
                "(EncoderOutput.node_poses / node_pose_mask)"
            )
        b, q = enc.batch_size, c.num_queries
        points = self.intention_points
        centres = node_centres(enc.node_poses, enc.node_pose_mask)
        origin = centres.new_zeros(b, 1, 2)
        tokens = torch.cat([self.agent_proj(enc.motion)[:, None], self.node_proj(enc.nodes)], 1)
        token_pos = self.token_pos_embed(torch.cat([origin, centres], 1))
        static = self.intention_embed(points)[None]  # (1, Q, D)
        content = self.motion_proj(enc.motion)[:, None].expand(b, q, c.d_model)
        anchor = self.ramp[:, None] * points[:, None, :] if c.regress_offsets else None  # (Q, F, 2)
        path = points[None, :, None, :].expand(b, q, 1, 2)
        endpoint = points[None].expand(b, q, 2)
        outputs: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
        for layer, head in zip(self.layers, self.heads, strict=True):
            index, mask = local_nodes(centres, enc.node_mask, path, c.num_local_nodes)
            # token 0 is h_motion, which every query sees; node n is token n + 1
            index = torch.cat([index.new_zeros(b, q, 1), index + 1], -1)
            mask = torch.cat([mask.new_ones(b, q, 1), mask], -1)
            pos = static + self.search_embed(endpoint)
            content = layer(content, pos, tokens, token_pos, index, mask)
            mean, log_sigma, rho, logits = head(content)
            if anchor is not None:
                mean = mean + anchor
            outputs.append((mean, log_sigma, rho, logits))
            # the dynamic search query and the next collection follow this layer's prediction
            endpoint = mean[:, :, -1].detach()
            path = mean[:, :, self.search_steps].detach()
        means, log_sigmas, rhos, logits = (torch.stack(x) for x in zip(*outputs, strict=True))
        chosen = nms_select(means[-1, :, :, -1], logits[-1], c.num_modes, c.nms_dist)
        traj = means[-1].gather(1, chosen[:, :, None, None].expand(-1, -1, c.future_steps, 2))
        kept_logits = logits[-1].gather(1, chosen)
        aux = {"means": means, "log_sigmas": log_sigmas, "rhos": rhos, "logits": logits, "queries": chosen}
        return Prediction(traj=traj, probs=kept_logits.softmax(-1), aux=aux)

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        """Per layer: NLL of the positive query's Gaussians + CE of the scores (+ ADE); mean over layers."""
        aux, future = pred.aux, targets.future
        num_layers, b, q = aux["logits"].shape
        positive = nearest_query(self.intention_points, future[:, -1])
        rows = torch.arange(b, device=future.device)
        mean = aux["means"][:, rows, positive]  # (L, B, F, 2)
        nll = bivariate_nll(
            future[None], mean, aux["log_sigmas"][:, rows, positive], aux["rhos"][:, rows, positive]
        ).sum(-1)  # (L, B)
        cls = F.cross_entropy(
            aux["logits"].reshape(num_layers * b, q), positive.repeat(num_layers), reduction="none"
        )
        ade = displacement(mean.reshape(num_layers * b, 1, *mean.shape[2:]), future.repeat(num_layers, 1, 1))
        nll, cls, ade = nll.mean(), cls.mean(), ade.mean()
        total = nll + self.config.cls_weight * cls + self.config.reg_weight * ade
        return {"nll": nll, "cls": cls, "ade": ade.detach(), "total": total}

    def fit_priors(self, futures: np.ndarray, *, seed: int) -> dict[str, np.ndarray]:
        """Intention points: K-means (k-means++ seeded by ``seed``) of the futures' endpoints.

        With fewer distinct endpoints than queries (a tiny training split) the centres repeat: a repeated
        query is never a positive (ties go to the first) and NMS drops its copies."""
        ends = np.asarray(futures, np.float32)[:, -1]
        ends = ends[np.isfinite(ends).all(-1)]
        if len(ends) == 0:
            raise ValueError("mtr: no finite future endpoints to fit intention points on")
        q = self.config.num_queries
        k = min(q, len(ends))
        g = torch.Generator().manual_seed(seed)
        km = batched_kmeans(torch.from_numpy(ends)[None], k, self.config.kmeans_iters, g)
        centres = km.centres[0]
        if k < q:
            centres = centres[torch.arange(q) % k]
        return {"intention_points": centres.numpy().astype(np.float32)}


@hookimpl
def predzoo_register_decoders() -> list[type[MTRDecoder]]:
    return [MTRDecoder]
