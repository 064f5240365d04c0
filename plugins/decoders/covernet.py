"""CoverNet: multimodal prediction as classification over a fixed trajectory set (Phan-Minh et al., CVPR
2020, "CoverNet: Multimodal Behavior Prediction using Trajectory Sets").

The trajectory set is the paper's fixed ε set: a greedy set cover of the training futures under the
distance ``d(a, b) = max_t ||a_t − b_t||`` (metres). Starting from nothing, the greedy repeatedly adds the
training future that lies within ε of the most futures not yet covered, until every future is covered.
The head classifies: a context vector (multi-head attention from h_motion over all node encodings, as in
MTP) and one hidden layer give one logit per set member; invalid (unfilled) members get −inf. The output
is the K most probable members, with their probabilities renormalised over those K (the metrics score K
modes, and the paper's full distribution over the set has no K-mode form of its own).

Loss: cross-entropy to the member closest to the ground truth. Closest means the mean point-wise L2
distance by default (``target_distance = "mean"``, the distance the nuScenes devkit's CoverNet loss uses);
``"max"`` picks it under the set's own distance instead.

Chosen differently from the paper, and why:

* Backbone: the paper runs a ResNet-50 on a rasterised bird's-eye view plus the agent state and an FC
  layer of 4,096; here the shared graph encoder feeds an MTP-style attention pool and a 128-unit hidden
  layer, so the heads of the leaderboard differ only in what they predict.
* Only the fixed set (no dynamic or hybrid sets, which need the agent's dynamics model).
* The set lives in a buffer of fixed capacity ``max_set_size`` (checkpoints need fixed shapes). A cover
  that needs more members keeps the greedy's first ``max_set_size`` (those that cover the most) and
  warns; a few futures are then left uncovered. A cover with fewer than ``num_modes`` members is padded
  with the training futures farthest from it (still a subset of the training futures, still a cover), so
  the K output modes are distinct whenever the training data has K distinct futures.
* Before :meth:`CoverNetDecoder.fit_priors` the set is a fixed stand-in (a stationary member and K − 1
  straight lines of 30 m fanned ±30° about the heading, +y), so a freshly built model runs and trains.
* The greedy is deterministic (ties go to the lowest index), so the fit does not use the seed.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from predzoo import Decoder, EncoderDims, EncoderOutput, Prediction, Targets, hookimpl
from predzoo.model.layers import AttentionPool, ConcatLinear, masked_log_softmax, masked_softmax
from predzoo.model.sampling_decoder import displacement

#: the distance computations work on blocks of at most this many (row, column) pairs (float64: 32 MiB).
_BLOCK_PAIRS = 1 << 22


@dataclass(frozen=True)
class CoverNetConfig:
    #: K, the members output per target (the top K by probability).
    num_modes: int = 10
    future_steps: int = 12
    #: the cover's radius ε in metres under the max-over-steps L2 distance (paper: 2, 4 and 8 m).
    epsilon: float = 4.0
    #: the set buffer's capacity; large enough for ε = 2 m on a few thousand futures.
    max_set_size: int = 2048
    embed_dim: int = 128
    num_heads: int = 32
    #: hidden layer between [h_motion, C] and the logits.
    hidden_dim: int = 128
    #: how the loss picks the member closest to the ground truth: mean or max point-wise L2 distance.
    target_distance: Literal["mean", "max"] = "mean"

    def __post_init__(self) -> None:
        if not self.epsilon > 0:
            raise ValueError(f"epsilon ({self.epsilon}) must be > 0 m")
        if self.num_modes < 1 or self.future_steps < 1:
            raise ValueError("num_modes and future_steps must be >= 1")
        if self.max_set_size < self.num_modes:
            raise ValueError(f"max_set_size ({self.max_set_size}) must be >= num_modes ({self.num_modes})")
        if self.target_distance not in ("mean", "max"):
            raise ValueError(f"target_distance must be 'mean' or 'max', got {self.target_distance!r}")


def max_step_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(n, m)`` distances ``max_t ||a_t − b_t||`` between trajectories ``a`` (n, F, 2) and ``b`` (m, F, 2),
    in float64 so that a cover and a later check of it agree at the ε boundary."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    out = np.zeros((a.shape[0], b.shape[0]))
    rows = max(1, _BLOCK_PAIRS // max(1, b.shape[0]))
    for start in range(0, a.shape[0], rows):
        blk = out[start : start + rows]
        for t in range(a.shape[1]):  # per step: 2-D temporaries only, never an (n, m, F, 2) array
            dx = a[start : start + rows, None, t, 0] - b[None, :, t, 0]
            dy = a[start : start + rows, None, t, 1] - b[None, :, t, 1]
            np.maximum(blk, dx * dx + dy * dy, out=blk)
    return np.sqrt(out, out=out)


def within(a: np.ndarray, b: np.ndarray, epsilon: float) -> np.ndarray:
    """``(n, m)`` bool, ``max_t ||a_t − b_t|| <= epsilon``, in float64.

    Steps are checked from the last one back, each only for the pairs still in: futures diverge most at
    the horizon, so the dense first check rules out most pairs and the others touch few (exact, as the
    max over steps is at least any one step's distance).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    eps2 = float(epsilon) * float(epsilon)
    last = a.shape[1] - 1
    dx = a[:, None, last, 0] - b[None, :, last, 0]
    dy = a[:, None, last, 1] - b[None, :, last, 1]
    near = dx * dx + dy * dy <= eps2
    i, j = np.nonzero(near)
    for t in range(last - 1, -1, -1):
        dx = a[i, t, 0] - b[j, t, 0]
        dy = a[i, t, 1] - b[j, t, 1]
        out = dx * dx + dy * dy > eps2
        near[i[out], j[out]] = False
        keep = ~out
        i, j = i[keep], j[keep]
    return near


def _neighbourhoods(futures: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """Who covers whom, bit-packed (``(N, ⌈N/8⌉)`` uint8: N²/8 bytes, 2 MB for 4,000 futures), and the
    ``(N,)`` size of each neighbourhood."""
    n = futures.shape[0]
    packed = np.empty((n, (n + 7) // 8), np.uint8)
    counts = np.empty(n, np.int64)
    rows = max(1, _BLOCK_PAIRS // n)
    for start in range(0, n, rows):
        near = within(futures[start : start + rows], futures, epsilon)
        packed[start : start + rows] = np.packbits(near, axis=1)
        counts[start : start + rows] = near.sum(1)
    return packed, counts


def greedy_cover(futures: np.ndarray, epsilon: float, max_size: int | None = None) -> tuple[np.ndarray, int]:
    """Indices of the greedy ε cover of ``futures`` (N, F, 2), in the order picked, and how many futures
    it leaves uncovered (0 unless ``max_size`` stopped it).

    Each step adds the future whose ε neighbourhood holds the most uncovered futures (ties: the lowest
    index). The neighbourhood relation is symmetric, so when futures S become covered, every candidate's
    count drops by its number of neighbours in S: the counts stay exact at a total cost of one pass over
    the N × N relation.
    """
    n = futures.shape[0]
    packed, counts = _neighbourhoods(futures, epsilon)
    uncovered = np.ones(n, bool)
    chosen: list[int] = []
    rows = max(1, _BLOCK_PAIRS // n)
    while (max_size is None or len(chosen) < max_size) and counts.max(initial=0) > 0:
        pick = int(counts.argmax())
        chosen.append(pick)
        near = np.unpackbits(packed[pick], count=n).astype(bool)
        newly = np.flatnonzero(near & uncovered)
        uncovered[newly] = False
        for start in range(0, newly.size, rows):
            block = np.unpackbits(packed[newly[start : start + rows]], axis=1, count=n)
            counts -= block.sum(0, dtype=np.int64)
    return np.asarray(chosen, np.int64), int(uncovered.sum())


def pad_farthest(futures: np.ndarray, chosen: np.ndarray, size: int) -> np.ndarray:
    """``chosen`` extended to ``size`` members (or all N) by repeatedly adding the future farthest from
    the members so far (ties: the lowest index)."""
    n = futures.shape[0]
    picked = list(chosen.tolist())
    if len(picked) >= min(size, n):
        return chosen
    gap = max_step_distance(futures, futures[picked]).min(1) if picked else np.full(n, np.inf)
    taken = np.zeros(n, bool)
    taken[picked] = True
    while len(picked) < min(size, n):
        pick = int(np.where(taken, -1.0, gap).argmax())
        picked.append(pick)
        taken[pick] = True
        gap = np.minimum(gap, max_step_distance(futures, futures[pick : pick + 1])[:, 0])
    return np.asarray(picked, np.int64)


def default_set(num_modes: int, future_steps: int, length: float = 30.0, spread: float = 30.0) -> Tensor:
    """``(num_modes, F, 2)`` the stand-in set before fitting: member 0 stationary, then straight lines of
    ``length`` metres at constant speed, fanned over ±``spread`` degrees about the heading (+y)."""
    out = torch.zeros(num_modes, future_steps, 2)
    if num_modes > 1:
        degrees = torch.linspace(-spread, spread, num_modes - 1) if num_modes > 2 else torch.zeros(1)
        angles = degrees * (math.pi / 180.0)
        along = torch.arange(1, future_steps + 1, dtype=torch.float32) * (length / future_steps)
        out[1:, :, 0] = angles.sin()[:, None] * along
        out[1:, :, 1] = angles.cos()[:, None] * along
    return out


class CoverNetDecoder(Decoder):
    """Attention context → one logit per member of a fitted trajectory set; the top K members are the
    modes (classification only: the members are never regressed)."""

    name = "covernet"
    Config = CoverNetConfig
    learns_priors = True

    trajectory_set: Tensor
    set_mask: Tensor

    def __init__(self, config: CoverNetConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        self.attention = AttentionPool(d.motion, d.node, c.embed_dim, c.num_heads)
        self.hidden = ConcatLinear([d.motion, c.embed_dim], c.hidden_dim)
        self.logit_head = nn.Linear(c.hidden_dim, c.max_set_size)
        trajectory_set = torch.zeros(c.max_set_size, c.future_steps, 2)
        trajectory_set[: c.num_modes] = default_set(c.num_modes, c.future_steps)
        set_mask = torch.zeros(c.max_set_size, dtype=torch.bool)
        set_mask[: c.num_modes] = True
        self.register_buffer("trajectory_set", trajectory_set)
        self.register_buffer("set_mask", set_mask)

    @property
    def set_size(self) -> int:
        """How many members the set holds now."""
        return int(self.set_mask.sum())

    def fit_priors(self, futures: np.ndarray, *, seed: int) -> dict[str, np.ndarray]:
        """The greedy ε cover of ``futures`` (N, F, 2), as ``trajectory_set`` and ``set_mask``.

        ``seed`` is not used: the greedy has no randomness (ties go to the lowest index)."""
        del seed
        c = self.config
        futures = np.asarray(futures, np.float32)
        if futures.ndim != 3 or futures.shape[1:] != (c.future_steps, 2):
            raise ValueError(
                f"{self.name}: futures of shape (N, {c.future_steps}, 2) expected, got {futures.shape}"
            )
        if futures.shape[0] == 0:
            raise ValueError(f"{self.name}: no futures to fit a trajectory set on")
        if not np.isfinite(futures).all():
            raise ValueError(f"{self.name}: the futures hold non-finite values")
        chosen, left = greedy_cover(futures, c.epsilon, c.max_set_size)
        if left:
            warnings.warn(
                f"{self.name}: the ε = {c.epsilon} m cover needs more than max_set_size = {c.max_set_size} "
                f"members; keeping the greedy's first {c.max_set_size}, which leave {left} of "
                f"{futures.shape[0]} training futures uncovered",
                RuntimeWarning,
                stacklevel=2,
            )
        chosen = pad_farthest(futures, chosen, c.num_modes)
        trajectory_set = np.zeros((c.max_set_size, c.future_steps, 2), np.float32)
        trajectory_set[: chosen.size] = futures[chosen]
        set_mask = np.zeros(c.max_set_size, bool)
        set_mask[: chosen.size] = True
        return {"trajectory_set": trajectory_set, "set_mask": set_mask}

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        k = self.config.num_modes
        context = self.attention(enc.motion, enc.nodes, enc.node_mask)
        h = F.leaky_relu(self.hidden(enc.motion, context))
        logits = self.logit_head(h).masked_fill(~self.set_mask, float("-inf"))
        top, index = logits.topk(k, dim=-1, sorted=True)  # descending: most likely first
        probs = masked_softmax(top, self.set_mask[index])  # renormalised over the K shown
        return Prediction(traj=self.trajectory_set[index], probs=probs, aux={"logits": logits})

    def target_members(self, future: Tensor) -> Tensor:
        """``(B,)`` index of the valid member closest to each ground truth ``future`` (B, F, 2).

        Only the buffer's prefix up to the last valid member is compared (a fitted set is a prefix), so
        the cost follows the set's size, not the buffer's capacity."""
        used = int(self.set_mask.nonzero().max()) + 1  # the mask is never empty
        members, mask = self.trajectory_set[:used], self.set_mask[:used]
        gaps = (members[None] - future[:, None]).norm(dim=-1)  # (B, M, F)
        dist = gaps.mean(-1) if self.config.target_distance == "mean" else gaps.amax(-1)
        return dist.masked_fill(~mask, float("inf")).argmin(-1)

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        with torch.no_grad():
            best = self.target_members(targets.future)
            best_ade = displacement(self.trajectory_set[best][:, None], targets.future)[:, 0]
        log_probs = masked_log_softmax(pred.aux["logits"], self.set_mask.expand_as(pred.aux["logits"]))
        cls = -log_probs.gather(1, best[:, None]).mean()
        #: ``set_ade``: the ADE of the target member, the floor the set puts under min-ADE (no gradient).
        return {"cls": cls, "set_ade": best_ade.mean(), "total": cls}


@hookimpl
def predzoo_register_decoders() -> list[type[CoverNetDecoder]]:
    return [CoverNetDecoder]
