"""Argoverse 2 motion forecasting as a dataset plugin (``--dataset av2``), built on the official ``av2``.

Registered like any third party's plugin; it imports ``av2`` only when used, so ``predzoo plugins`` lists
it, and every other command works, without the optional extra (``pip install 'predzoo[av2]'``).
"""

from __future__ import annotations

from predzoo_plugins.datasets.av2.adapter import AV2Adapter

from predzoo import hookimpl

__all__ = ["AV2Adapter"]


@hookimpl
def predzoo_register_datasets() -> list[type[AV2Adapter]]:
    return [AV2Adapter]
