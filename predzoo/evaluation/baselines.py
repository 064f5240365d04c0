"""Physics baselines that need no training: the yardstick ``predzoo run`` prints beside the model."""

from __future__ import annotations

import torch

from predzoo.data.batch import Batch
from predzoo.model.types import Prediction


def constant_velocity(batch: Batch, steps: int | None = None, dt: float = 0.5) -> Prediction:
    """One mode: the target keeps its current velocity (from its last two positions; from its speed
    along its heading, +y, when it has no earlier position)."""
    steps = steps or batch.target_future.shape[1]
    hist, mask = batch.target_hist, batch.target_hist_mask
    now = hist[:, -1, :2]
    has_prev = mask[:, -2] & mask[:, -1]
    from_positions = (now - hist[:, -2, :2]) / dt
    from_speed = torch.stack([torch.zeros_like(hist[:, -1, 2]), hist[:, -1, 2]], dim=-1)
    velocity = torch.where(has_prev[:, None], from_positions, from_speed)
    t = torch.arange(1, steps + 1, dtype=hist.dtype, device=hist.device) * dt
    traj = now[:, None, None, :] + velocity[:, None, None, :] * t[None, None, :, None]
    return Prediction(traj=traj, probs=torch.ones(traj.shape[:2], dtype=hist.dtype, device=hist.device))
