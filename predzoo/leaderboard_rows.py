"""Leaderboard tables and their rows: what ``registry.toml``'s ``[leaderboard]`` section and the plugins'
``predzoo_register_leaderboard_rows`` hook both describe.

These are plain values exchanged through a hook, so they live below the hook specs and the registry that
produce and consume them, and import nothing of predzoo.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class LeaderboardRow:
    """One row of a leaderboard table: a combination to train and score, and how to label it.

    ``encoder`` names an encoder preset; ``decoder`` a decoder preset of ``registry.toml`` or, for rows
    that plugins add, a decoder plugin name (built with its defaults).
    """

    table: str
    encoder: str
    decoder: str
    label: str | None = None
    #: the paper's reported values for this row, by metric name, for side-by-side reports.
    paper: dict[str, float] = field(default_factory=dict)
    #: decoder presets to choose between on the model-selection split (``decoder`` among them): every one
    #: is trained, and the row shows the one with the lowest validation metric (a hyper-parameter such as
    #: CoverNet's ε, chosen without looking at the test split).
    choose: tuple[str, ...] = ()

    @property
    def title(self) -> str:
        return self.label or f"{self.encoder} + {self.decoder}"


@dataclass(frozen=True)
class LeaderboardTable:
    name: str
    caption: str
    metrics: tuple[str, ...]
    rows: tuple[LeaderboardRow, ...]
    #: where it comes from in the paper, e.g. "Table 2".
    source: str | None = None
