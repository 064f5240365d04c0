"""Hook specifications: the whole extension surface of predzoo, in one module.

A plugin is a module (or object) with functions marked ``@predzoo.hookimpl`` whose names match the specs
below; it may accept any subset of a spec's arguments. Third parties declare the module under the
entry-point group ``predzoo`` in their ``pyproject.toml``::

    [project.entry-points.predzoo]
    constvel = "predzoo_constvel"

predzoo's own components in ``plugins/`` are registered the same way. The registry (:mod:`predzoo.registry`)
calls each hook once per plugin manager, the first time it is consulted, and flattens the answers; a name
registered twice is resolved as :mod:`predzoo.registry.components` describes (never last-one-wins).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from predzoo.data.adapter import DatasetAdapter
    from predzoo.leaderboard_rows import LeaderboardRow
    from predzoo.model.base import Decoder, GraphLayer

#: the project name that ties specs and implementations together.
PROJECT = "predzoo"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


# -------------------------------------------------------------------------
# Model components
# -------------------------------------------------------------------------


@hookspec
def predzoo_register_graph_layers() -> list[type[GraphLayer]]:
    """Called once per plugin manager, at the first registry lookup, to collect graph layers for the
    encoder's graph-layer slot.

    :returns: the :class:`~predzoo.GraphLayer` subclasses this plugin adds, each with a unique lower
        snake-case ``name`` (``none``, ``gcn`` and ``gat`` are built in).

    Example::

        @hookimpl
        def predzoo_register_graph_layers():
            return [GINLayer]
    """


@hookspec
def predzoo_register_decoders() -> list[type[Decoder]]:
    """Called once per plugin manager, at the first registry lookup, to collect prediction heads.

    :returns: the :class:`~predzoo.Decoder` subclasses this plugin adds, each with a unique lower
        snake-case ``name`` and a frozen dataclass ``Config`` holding its defaults.

    Example::

        @hookimpl
        def predzoo_register_decoders():
            return [ConstantVelocityDecoder]
    """


# -------------------------------------------------------------------------
# Data
# -------------------------------------------------------------------------


@hookspec
def predzoo_register_datasets() -> list[type[DatasetAdapter]]:
    """Called once per plugin manager, at the first registry lookup, to collect dataset adapters.

    :returns: the :class:`~predzoo.DatasetAdapter` subclasses this plugin adds, each with a unique
        ``name``; an adapter turns a dataroot into :class:`~predzoo.SceneSample` records.

    Example::

        @hookimpl
        def predzoo_register_datasets():
            return [ArgoverseAdapter]
    """


# -------------------------------------------------------------------------
# Reports
# -------------------------------------------------------------------------


@hookspec
def predzoo_register_leaderboard_rows() -> list[LeaderboardRow] | None:
    """Called once per plugin manager, when the leaderboard's tables are first assembled (after those of
    ``registry.toml``), to collect rows that plugins add.

    :returns: extra :class:`~predzoo.LeaderboardRow` entries (a table name, an encoder preset, a
        decoder preset or plugin name, and a label), or ``None`` to add nothing. A row naming a table
        that ``registry.toml`` does not list starts a new table.

    Example::

        @hookimpl
        def predzoo_register_leaderboard_rows():
            return [LeaderboardRow(table="decoder_ablation", encoder="gat2", decoder="constvel",
                                   label="Constant velocity")]
    """
