"""Built-in graph layers for the encoder's graph-layer slot (paper appendix A.4): none, GCN, GAT, one a module.

Each follows torch-geometric's convention: ``forward(x, edge_index)`` on the batch's real nodes, one
disconnected graph, the feature size kept. The encoder passes successor (+ proximal) edges made
undirected; ``GCNConv`` and ``GATConv`` add the self loops themselves. As in the public reference, each
layer's output is added to its input (``residual=True``), so stacking layers refines the encodings.
"""

from __future__ import annotations

from predzoo_plugins.graph_layers.gat import GATConfig, GATLayer
from predzoo_plugins.graph_layers.gcn import GCNConfig, GCNLayer
from predzoo_plugins.graph_layers.none import NoneLayer

from predzoo import GraphLayer, hookimpl

__all__ = ["GATConfig", "GATLayer", "GCNConfig", "GCNLayer", "NoneLayer"]


@hookimpl
def predzoo_register_graph_layers() -> list[type[GraphLayer]]:
    return [NoneLayer, GCNLayer, GATLayer]
