"""The base class of dataset plugins (hook ``predzoo_register_datasets``)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from predzoo.errors import SubmissionError
from predzoo.options import Configurable, NoConfig
from predzoo.scene_config import SceneConfig
from predzoo.schema import SceneSample

if TYPE_CHECKING:
    from predzoo.data.batch import Batch
    from predzoo.model.types import Prediction

#: the dataset of a dataroot or cache that names none: nuScenes' format, the one SUMO-town is written in
DEFAULT_DATASET = "nuscenes"

#: writes ``(batch, agent-frame prediction)`` pairs of a cache with this scene config to a file; the count
SubmissionWriter = Callable[[Path, "Iterable[tuple[Batch, Prediction]]", SceneConfig], int]


@dataclass(frozen=True)
class SubmissionFormat:
    """A benchmark's challenge submission file: ``predzoo submit`` checks ``--out`` against ``suffix``
    before any prediction, then hands the predictions to ``write``."""

    #: the file suffix, with its dot (``.parquet``)
    suffix: str
    #: what the file is, for messages (``the AV2 challenge parquet``)
    description: str
    write: SubmissionWriter


class DatasetAdapter(Configurable):
    """Turns a dataroot into agent-centric :class:`~predzoo.schema.SceneSample` records.

    A subclass declares ``name`` (its registry key, e.g. ``av2``), optionally ``Config`` (a frozen
    dataclass of its options) and ``splits``, and implements :meth:`split_tokens` and :meth:`build`, which
    ``predzoo data prepare`` calls (in forked workers, one token at a time). :meth:`default_scene` gives
    the dataset's own time base (frequency, history, horizon): the cache, the model's output length and
    the metrics follow it. :meth:`recognizes` lets predzoo pick an adapter for a dataroot;
    :meth:`submission_format` is the benchmark's challenge file, for ``predzoo submit``;
    :meth:`synthesize_sumo_town` writes SUMO-town in the dataset's format. Every command reaches a
    dataset through these alone: predzoo's core names none.

    Construction should be cheap (checks of the dataroot's layout): ``evaluate`` opens an adapter only
    for its maps and benchmark metrics, so anything expensive is best loaded on first use.
    """

    Config: ClassVar[type] = NoConfig
    #: the split names :meth:`split_tokens` accepts; ``predzoo run`` uses ``train``, ``train_val``, ``val``.
    splits: ClassVar[tuple[str, ...]] = ()
    #: the metrics ``predzoo run`` prints for this dataset (None: the nuScenes leaderboard's columns).
    table_metrics: ClassVar[tuple[str, ...] | None] = None

    def __init__(
        self, dataroot: str | Path, config: Any = None, scene: SceneConfig | None = None, version: str = ""
    ) -> None:
        self.dataroot = Path(dataroot)
        self.config = self.make_config(config)
        self.scene = scene or self.default_scene()
        #: the dataroot's table version where the format has one (nuScenes' ``v1.0-trainval``); it is
        #: part of a cache's key either way
        self.version = version

    @classmethod
    def open(
        cls, dataroot: str | Path, *, version: str = "", scene: SceneConfig | None = None, config: Any = None
    ) -> DatasetAdapter:
        """The adapter on ``dataroot``: what the registry calls (``open_dataset``). A format whose
        constructor needs the table ``version`` overrides this; others get it set afterwards."""
        adapter = cls(dataroot, config, scene)
        adapter.version = version
        return adapter

    @classmethod
    def key_tag(cls) -> str | None:
        """The name that caches, data sources and leaderboard runs of this dataset carry in their keys and
        folder names; None keeps them as they were before datasets were plugins (nuScenes' alone)."""
        return cls.name

    @classmethod
    def kind(cls) -> str:
        return "dataset"

    @classmethod
    def default_scene(cls) -> SceneConfig:
        """The scene config of this dataset's benchmark (nuScenes': 2 Hz, 2 s of history, 12 points)."""
        return SceneConfig()

    @classmethod
    def recognizes(cls, dataroot: str | Path) -> bool:
        """Whether ``dataroot`` looks like this adapter's format (cheap: a few ``stat`` calls)."""
        return False

    @classmethod
    def synthesize_sumo_town(
        cls, out: str | Path, preset: str, seed: int, progress: Callable[[str, float], None] | None = None
    ) -> Path:
        """Write SUMO-town ``preset`` in this dataset's format at ``out`` (or reuse it): what
        ``predzoo data synth --format NAME`` and ``predzoo run --dataset NAME`` with no dataroot call.
        A dataset without a writer says so in one line."""
        from predzoo.errors import PredzooError

        raise PredzooError(
            f"dataset {cls.name!r} cannot write SUMO-town in its format; give its data with --dataroot"
        )

    def split_tokens(self, split: str) -> list[str]:
        """The targets of ``split`` in a stable order; an unknown or empty split raises ``DatarootError``."""
        raise NotImplementedError(f"{type(self).__name__}.split_tokens")

    def build(self, token: str) -> tuple[SceneSample, Counter]:
        """The sample of ``token`` and notes to count; ``SkipSample`` (one line) for a target that cannot be used."""
        raise NotImplementedError(f"{type(self).__name__}.build")

    def scene_of(self, tokens: Sequence[str]) -> list[str]:
        """The independent unit each target was drawn in (its scene, log or scenario), which the
        leaderboard clusters its intervals by: targets of one scene share its traffic and often an agent.
        By default every target is its own unit; a dataset with scenes overrides this."""
        return list(tokens)

    def preload(self, tokens: Sequence[str]) -> None:
        """Load what ``tokens`` share (maps) before workers fork, so they share it; nothing by default."""

    def release_tables(self) -> None:
        """Free what :meth:`build` no longer needs before workers fork; nothing by default."""

    def eval_maps(self) -> Any:
        """Scoring geometry for the off-road metric (an :class:`~predzoo.evaluation.maps.EvalMaps`), or None."""
        return None

    def benchmark_metrics(self) -> Any:
        """An accumulator (``update(prediction, batch)``, ``compute() -> dict``) of the dataset's own
        benchmark metrics, reported beside predzoo's; None when it has none."""
        return None

    @classmethod
    def submission_format(cls) -> SubmissionFormat:
        """The dataset's challenge submission (``predzoo submit --dataset NAME``); by default it has none,
        so ``submit`` stops with one line before it loads a model."""
        raise SubmissionError(
            f"dataset '{cls.name}' has no challenge submission format "
            f"({cls.__name__} does not define submission_format())"
        )

    def samples(self, split: str) -> Iterator[SceneSample]:
        """The usable samples of ``split``, in a stable order (skipped targets left out)."""
        from predzoo.data.scene import SkipSample

        for token in self.split_tokens(split):
            try:
                yield self.build(token)[0]
            except SkipSample:
                continue
