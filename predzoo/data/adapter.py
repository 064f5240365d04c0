"""The base class of dataset plugins (hook ``predzoo_register_datasets``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

from predzoo.model.base import Configurable, NoConfig
from predzoo.schema import SceneSample


class DatasetAdapter(Configurable):
    """Turns a dataroot into agent-centric :class:`~predzoo.schema.SceneSample` records.

    A subclass declares ``name`` (its registry key, e.g. ``nuscenes``) and optionally ``Config`` (a frozen
    dataclass of its options), and implements :meth:`samples`. :meth:`recognizes` lets predzoo pick an
    adapter for a dataroot the user points at.
    """

    Config: ClassVar[type] = NoConfig

    def __init__(self, dataroot: str | Path, config: Any = None) -> None:
        self.dataroot = Path(dataroot)
        self.config = self.make_config(config)

    @classmethod
    def kind(cls) -> str:
        return "dataset"

    @classmethod
    def recognizes(cls, dataroot: str | Path) -> bool:
        """Whether ``dataroot`` looks like this adapter's format (cheap: a few ``stat`` calls)."""
        return False

    def samples(self, split: str) -> Iterator[SceneSample]:
        """The samples of ``split`` (e.g. ``train``, ``train_val``, ``val``), in a stable order."""
        raise NotImplementedError(f"{type(self).__name__}.samples")
