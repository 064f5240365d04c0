"""Built-in graph layers for the encoder's graph-layer slot (paper appendix A.4): none, GCN, GAT.

Each follows torch-geometric's convention: ``forward(x, edge_index)`` on the batch's real nodes, one
disconnected graph, the feature size kept. The encoder passes successor (+ proximal) edges made
undirected; ``GCNConv`` and ``GATConv`` add the self loops themselves. As in the public reference, each
layer's output is added to its input (``residual=True``), so stacking layers refines the encodings.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn
from torch_geometric.nn import GATConv, GCNConv

from predzoo import GraphLayer, hookimpl


class NoneLayer(GraphLayer):
    r"""The identity: node encodings pass through unchanged (paper Table 2, rows without GNN layers).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F)`, edge indices :math:`(2, |\mathcal{E}|)`
        - **output:** node features :math:`(|\mathcal{V}|, F)`
    """

    name = "none"

    def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
        return x


class _ConvLayer(GraphLayer):
    """A torch-geometric convolution in the slot, its output added to its input when ``residual``."""

    conv: nn.Module

    def reset_parameters(self) -> None:
        self.conv.reset_parameters()

    def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
        out = self.conv(x, edge_index)
        return x + out if self.config.residual else out


@dataclass(frozen=True)
class GCNConfig:
    #: add the layer's input to its output.
    residual: bool = True
    #: Kipf & Welling's "improved" variant (self loops weighted 2).
    improved: bool = False


class GCNLayer(_ConvLayer):
    r"""Graph convolution from `Kipf & Welling (2017) <https://arxiv.org/abs/1609.02907>`_:
    :math:`\mathbf{x}' = \mathbf{x} + \hat{D}^{-1/2}\hat{A}\hat{D}^{-1/2}\mathbf{x}\Theta`, with
    :math:`\hat{A} = A + I` over successor and proximal edges treated as bidirectional.

    Args:
        channels: node feature size (32), kept.
        config: :class:`GCNConfig` (``residual=True``, ``improved=False``).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F)`, edge indices :math:`(2, |\mathcal{E}|)`
        - **output:** node features :math:`(|\mathcal{V}|, F)`
    """

    name = "gcn"
    Config = GCNConfig

    def __init__(self, channels: int, config: GCNConfig | None = None) -> None:
        super().__init__(channels, config)
        self.conv = GCNConv(channels, channels, improved=self.config.improved)
        self.reset_parameters()


@dataclass(frozen=True)
class GATConfig:
    #: attention heads; with more than one, heads are averaged so the size is kept.
    heads: int = 1
    residual: bool = True
    negative_slope: float = 0.2
    dropout: float = 0.0


class GATLayer(_ConvLayer):
    r"""Graph attention from `Veličković et al. (2018) <https://arxiv.org/abs/1710.10903>`_:
    :math:`\mathbf{x}'_i = \mathbf{x}_i + \sum_{j \in \mathcal{N}(i) \cup \{i\}} \alpha_{ij}\Theta\mathbf{x}_j`,
    one head by default (paper appendix A.4), over successor and proximal edges treated as bidirectional.

    Args:
        channels: node feature size (32), kept.
        config: :class:`GATConfig` (``heads=1``, ``residual=True``, ``negative_slope=0.2``, ``dropout=0``).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F)`, edge indices :math:`(2, |\mathcal{E}|)`
        - **output:** node features :math:`(|\mathcal{V}|, F)`
    """

    name = "gat"
    Config = GATConfig

    def __init__(self, channels: int, config: GATConfig | None = None) -> None:
        super().__init__(channels, config)
        c = self.config
        self.conv = GATConv(
            channels,
            channels,
            heads=c.heads,
            concat=False,
            negative_slope=c.negative_slope,
            dropout=c.dropout,
        )
        self.reset_parameters()


@hookimpl
def predzoo_register_graph_layers() -> list[type[GraphLayer]]:
    return [NoneLayer, GCNLayer, GATLayer]
