"""GCN (Kipf & Welling) in the graph-layer slot; torch-geometric is imported when a layer is built."""

from __future__ import annotations

from dataclasses import dataclass

from predzoo_plugins.graph_layers.conv import ConvLayer


@dataclass(frozen=True)
class GCNConfig:
    #: add the layer's input to its output.
    residual: bool = True
    #: Kipf & Welling's "improved" variant (self loops weighted 2).
    improved: bool = False


class GCNLayer(ConvLayer):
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
        from torch_geometric.nn import GCNConv

        self.conv = GCNConv(channels, channels, improved=self.config.improved)
        self.reset_parameters()
