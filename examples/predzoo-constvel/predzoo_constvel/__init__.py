"""A constant-velocity decoder: the physics baseline every learned predictor should beat.

It extrapolates the target's last displacement between its two latest valid history steps (or, with a
single valid step, its speed along its heading, +y in the agent frame). It has no parameters, so its
``total`` loss is a constant with no gradient to give; ``ade`` is reported for logging.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from predzoo import Decoder, EncoderOutput, LeaderboardRow, Prediction, Targets, hookimpl


@dataclass(frozen=True)
class ConstantVelocityConfig:
    future_steps: int = 12
    #: history and future sampling rate, to turn speed (m/s) into a step (m).
    frequency_hz: float = 2.0


class ConstantVelocityDecoder(Decoder):
    """One mode with probability 1: the target keeps its current velocity."""

    name = "constvel"
    Config = ConstantVelocityConfig

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        hist, mask = enc.target_hist, enc.target_hist_mask
        b, t, _ = hist.shape
        steps = torch.arange(t, device=hist.device).expand(b, t)
        last = torch.where(mask, steps, -1).amax(-1).clamp_min(0)
        prev = torch.where(mask & (steps < last[:, None]), steps, -1).amax(-1)
        rows = torch.arange(b, device=hist.device)
        here = hist[rows, last, :2]
        by_speed = torch.stack(
            [torch.zeros_like(here[:, 0]), hist[rows, last, 2] / self.config.frequency_hz], -1
        )
        step = torch.where((prev >= 0)[:, None], here - hist[rows, prev.clamp_min(0), :2], by_speed)
        ahead = torch.arange(1, self.config.future_steps + 1, device=hist.device, dtype=hist.dtype)
        traj = here[:, None] + ahead[None, :, None] * step[:, None]
        return Prediction(traj=traj[:, None], probs=torch.ones(b, 1, device=hist.device))

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        ade = (pred.traj[:, 0] - targets.future).norm(dim=-1).mean()
        return {"ade": ade, "total": torch.zeros((), device=ade.device, requires_grad=True)}


@hookimpl
def predzoo_register_decoders() -> list[type[Decoder]]:
    return [ConstantVelocityDecoder]


@hookimpl
def predzoo_register_leaderboard_rows() -> list[LeaderboardRow]:
    return [
        LeaderboardRow(
            table="decoder_ablation", encoder="gat2", decoder="constvel", label="Constant velocity"
        )
    ]
