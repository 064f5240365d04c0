"""The encoder's config, apart from the encoder: ``registry.toml`` presets are parsed into it by code
that must not import torch (listing presets, the CLI's checks)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class EncoderConfig:
    """Encoder sizes and the ablation switches of paper Table 2 (defaults: the full ``gat2`` encoder)."""

    #: include proximal (lane-change) edges in the graph layers and in the traversal policy.
    proximal_edges: bool = True
    #: update node encodings with nearby agents' encodings (agent-node attention).
    agent_attention: bool = True
    #: registry name of the graph layer plugin (``none``, ``gcn``, ``gat``, or a third party's).
    graph_layer: str = "gat"
    num_layers: int = 2
    #: options for the graph layer's own ``Config``.
    graph_layer_options: dict[str, Any] = field(default_factory=dict)
    target_features: int = 5
    agent_features: int = 6
    node_features: int = 5
    #: append to every pose of a node a flag that is 1 when the node has no successor edge inside the
    #: crop (the lane leaves the extent or ends). The paper's node features (§3) have no such flag, so
    #: the default is off; the reference implementation (nachiket92/PGP, ``add_boundary_flag``) always
    #: appends it: set ``boundary_flag = true`` in an encoder preset for its choice.
    boundary_flag: bool = False
    #: size of the linear embedding before each GRU (16).
    embed_dim: int = 16
    #: GRU hidden size = size of every encoding (32).
    hidden_dim: int = 32

    def __post_init__(self) -> None:
        if self.num_layers < 0:
            raise ValueError(f"num_layers must be >= 0, got {self.num_layers}")
