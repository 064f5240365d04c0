"""The empty slot: no message passing."""

from __future__ import annotations

from torch import Tensor

from predzoo import GraphLayer


class NoneLayer(GraphLayer):
    r"""The identity: node encodings pass through unchanged (paper Table 2, rows without GNN layers).

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F)`, edge indices :math:`(2, |\mathcal{E}|)`
        - **output:** node features :math:`(|\mathcal{V}|, F)`
    """

    name = "none"

    def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
        return x
