"""GAT (Veličković et al.) in the graph-layer slot; torch-geometric is imported when a layer is built."""

from __future__ import annotations

from dataclasses import dataclass

from predzoo_plugins.graph_layers.conv import ConvLayer


@dataclass(frozen=True)
class GATConfig:
    #: attention heads; with more than one, heads are averaged so the size is kept.
    heads: int = 1
    residual: bool = True
    negative_slope: float = 0.2
    dropout: float = 0.0


class GATLayer(ConvLayer):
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
        from torch_geometric.nn import GATConv

        self.conv = GATConv(
            channels,
            channels,
            heads=c.heads,
            concat=False,
            negative_slope=c.negative_slope,
            dropout=c.dropout,
        )
        self.reset_parameters()
