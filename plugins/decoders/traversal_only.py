"""Traversal-only: the PGP decoder without the latent variable (paper appendix A.7).

Trajectories are conditioned on the route context C_k and h_motion alone, so samples that share a
traversal coincide: route diversity without motion-profile diversity (paper Table 5).
"""

from __future__ import annotations

from predzoo_plugins.decoders.pgp import PGPDecoder, TraversalConfig

from predzoo import hookimpl


class TraversalOnlyDecoder(PGPDecoder):
    """``MLP([h_motion, C_k] → 128 → 24)``: PGP with no z."""

    name = "traversal_only"
    Config = TraversalConfig


@hookimpl
def predzoo_register_decoders() -> list[type[TraversalOnlyDecoder]]:
    return [TraversalOnlyDecoder]
