"""What the torch-geometric convolutions in the slot share: a residual around the convolution."""

from __future__ import annotations

from torch import Tensor, nn

from predzoo import GraphLayer


class ConvLayer(GraphLayer):
    """A torch-geometric convolution in the slot, its output added to its input when ``residual``."""

    conv: nn.Module

    def reset_parameters(self) -> None:
        self.conv.reset_parameters()

    def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
        out = self.conv(x, edge_index)
        return x + out if self.config.residual else out
