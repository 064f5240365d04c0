"""``synthesize``: SUMO traffic on four generated towns, written as a nuScenes-format dataroot.

Pipeline per map (maps run two at a time; each is independent and seeded on its own, so the result does
not depend on the schedule): netgenerate → sumolib map layers → randomTrips demand → sumo FCD → scenes.
Then the scenes get real nuScenes scene names per prediction split and ``write_dataroot`` writes them.

The dataroot is built in a hidden sibling folder and renamed into place; ``predzoo-synth.json`` is written
last, so a folder without it was never completed. SUMO's own files live in a temporary folder and are
not kept: they carry timestamps, and nothing downstream reads them.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from predzoo.synth import nuscenes_format as writer
from predzoo.synth.nuscenes_format import MapLayers, SceneRecord

from .convert import Poses, build_scene, pick_egos, time_base_us, to_poses
from .demand import build_demand
from .network import NetSpec, build_network, read_network
from .presets import PRESETS, SPLIT_CAPACITY, SPLITS, Preset
from .simulate import STEP_S, read_fcd, run_sumo
from .targets import thin_targets
from .tools import SumoError, SumoTools

VERSION = "v1.0-trainval"
STAMP = "predzoo-synth.json"
#: bump when the generator's output changes for the same preset and seed, so cached dataroots rebuild
GENERATOR_VERSION = 1

Progress = Callable[[str, float], None]


@dataclass
class TownMap:
    """One simulated map: its layers, every pose of every agent, and the tools' wall times."""

    index: int
    spec: NetSpec
    layers: MapLayers
    poses: Poses
    seconds: dict[str, float] = field(default_factory=dict)
    fcd_rows: int = 0


@dataclass
class MapResult:
    layers: MapLayers
    scenes: dict[str, list[SceneRecord]]
    seconds: dict[str, float] = field(default_factory=dict)
    fcd_rows: int = 0


T = TypeVar("T")


def stamp_format(stamp: dict) -> str:
    """The format a stamp records; stamps written before the ``format`` key existed are nuScenes'."""
    return stamp.get("format", "nuscenes")


def stamp_matches(out: Path, expected: dict) -> bool:
    """Whether ``out`` holds a completed dataroot whose stamp has every item of ``expected``."""
    stamp = read_stamp(out)
    if stamp is None:
        return False
    stamp["format"] = stamp_format(stamp)
    return all(stamp.get(k) == v for k, v in expected.items())


def read_stamp(dataroot: str | Path) -> dict | None:
    """The stamp of a completed SUMO-town dataroot, or None."""
    try:
        return json.loads((Path(dataroot) / STAMP).read_text())
    except (OSError, ValueError):
        return None


def simulate_map(
    tools: SumoTools, preset: Preset, spec: NetSpec, map_index: int, seed: int, workdir: Path, step_s: float
) -> TownMap:
    """One map from network to poses, in SUMO's files under ``workdir``.

    Every tool gets its own seed from ``seed`` and the map's index, so a map's traffic does not depend on
    the schedule, and the nuScenes and AV2 formats share networks, demand and split windows (the AV2
    format simulates at its 10 Hz step, so its traffic is its own draw of the same demand).
    """
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    base = seed * 1000 + map_index * 100
    net = build_network(tools, spec, base + 1, workdir)
    sumo_net = read_network(net, spec.map_name, spec.margin)
    seconds["network"] = time.perf_counter() - t

    t = time.perf_counter()
    end_s = preset.end_s()
    routes = build_demand(tools, spec, net, end_s, base + 10, workdir)
    seconds["demand"] = time.perf_counter() - t

    t = time.perf_counter()
    fcd_path = run_sumo(
        tools, net, routes, end_s, preset.warmup_s, base + 20, workdir, spec.map_name, step_s=step_s
    )
    seconds["simulate"] = time.perf_counter() - t
    fcd = read_fcd(fcd_path, step_s)
    if len(fcd.frame) == 0:
        raise SumoError(f"sumo recorded no traffic on {spec.map_name} (FCD {fcd_path} is empty)")
    poses = to_poses(fcd, sumo_net.offset)
    return TownMap(map_index, spec, sumo_net.layers, poses, seconds, len(fcd.frame))


def simulate_town(
    preset: str,
    seed: int,
    per_map: Callable[[TownMap], T],
    report: Progress,
    *,
    step_s: float = STEP_S,
    sumo_home: str | Path | None = None,
    workers: int | None = None,
) -> list[T]:
    """Simulate every map of ``preset`` and return ``per_map`` of each, in the preset's map order.

    Maps run ``workers`` at a time (default: 2, or 1 on a single core); ``per_map`` runs in the map's
    worker, so turning poses into scenes overlaps the next map's simulation. Progress goes 0 → 0.7.
    """
    spec = PRESETS[preset]
    tools = SumoTools(sumo_home)
    tools.check()

    def one(i: int, net_spec: NetSpec, sumo_dir: Path) -> T:
        wd = sumo_dir / net_spec.map_name
        wd.mkdir()
        return per_map(simulate_map(tools, spec, net_spec, i, seed, wd, step_s))

    with tempfile.TemporaryDirectory(prefix="predzoo-sumo-") as sumo_dir:
        report("simulate", 0.0)
        results: list[T] = []
        with ThreadPoolExecutor(max_workers=workers or min(2, os.cpu_count() or 1)) as pool:
            futures = [pool.submit(one, i, m, Path(sumo_dir)) for i, m in enumerate(spec.maps)]
            try:
                for fut in futures:
                    results.append(fut.result())
                    report("simulate", 0.7 * len(results) / len(spec.maps))
            except BaseException:
                for fut in futures:  # maps not started yet are dropped; a running one finishes
                    fut.cancel()
                raise
    return results


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def build_dataroot(
    out: str | Path,
    stamp: dict,
    fill: Callable[[Path], dict],
    complete: Callable[[Path], bool] = lambda root: True,
) -> Path:
    """Build a dataroot at ``out`` atomically: reuse it if its stamp has every item of ``stamp`` and
    ``complete(out)`` holds (the format's own folders are there).

    ``fill(partial)`` writes everything into a hidden sibling folder and returns extra stamp items; the
    stamp is written last and the folder renamed into place, so a folder without a stamp was never
    completed, and an older dataroot (another preset or seed) is replaced only once the new one is whole.
    Never overwritten: a non-empty folder without a stamp, and a dataroot of another format.
    """
    out = Path(out)
    if stamp_matches(out, stamp) and complete(out):
        return out
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    existing = read_stamp(out) if out.is_dir() else None
    if out.is_dir() and any(out.iterdir()) and existing is None:
        raise FileExistsError(
            f"{out} is not empty and is not a SUMO-town dataroot (no {STAMP}); refusing to overwrite it"
        )
    if existing is not None and stamp_format(existing) != stamp_format(stamp):
        raise FileExistsError(
            f"{out} holds SUMO-town in {stamp_format(existing)} format, not {stamp_format(stamp)}; "
            "refusing to replace it (pick another --out)"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        full = {**stamp, **fill(partial)}
        (partial / STAMP).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / "old")
            os.replace(partial, out)
            _remove(trash)
        else:
            os.replace(partial, out)
    except BaseException:
        _remove(partial)
        raise
    return out


def check_preset(preset: str) -> None:
    if preset not in PRESETS:
        raise ValueError(f"unknown SUMO-town preset {preset!r} (known: {', '.join(sorted(PRESETS))})")


def _nuscenes_scenes(town: TownMap, preset: Preset, seed: int) -> MapResult:
    """The 20 s scenes of one map: per split time slot, up to ``egos_per_slot`` egos far apart."""
    t = time.perf_counter()
    poses, spec = town.poses, town.spec
    rng = np.random.default_rng([seed, town.index])
    scenes: dict[str, list[SceneRecord]] = {s: [] for s in SPLITS}
    for split, starts in preset.slot_starts().items():
        for t0 in starts:
            k0 = round(t0 / STEP_S)
            egos = pick_egos(poses, k0, preset.egos_per_slot, preset.ego_separation_m, rng)
            for ego in egos:
                desc = (
                    f"SUMO-town {spec.map_name} ({spec.kind}), t={t0:g}s, ego {poses.ids[ego[0]]}, "
                    f"preset {preset.name}, seed {seed}"
                )
                scenes[split].append(
                    build_scene(
                        poses, k0, ego, preset.agent_radius_m, spec.map_name, time_base_us(town.index), desc
                    )
                )
    seconds = {**town.seconds, "convert": time.perf_counter() - t}
    return MapResult(layers=town.layers, scenes=scenes, seconds=seconds, fcd_rows=town.fcd_rows)


def synthesize(
    out: str | Path,
    preset: str = "quick",
    seed: int = 0,
    progress: Progress | None = None,
    *,
    sumo_home: str | Path | None = None,
    workers: int | None = None,
) -> Path:
    """Generate the SUMO-town dataroot at ``out`` (or reuse it) and return its path.

    :param out: the dataroot folder to create; if it already holds a complete dataroot of the same
        preset and seed, it is returned at once.
    :param preset: one of :data:`PRESETS` (``quick``, ``full``, ``tiny``, ``leaderboard``).
    :param seed: seeds netgenerate, randomTrips, duarouter, sumo and the choice of egos.
    :param progress: optional ``(stage, fraction)`` callback.
    :param sumo_home: the SUMO installation (default ``$SUMO_HOME``, else the eclipse-sumo wheel).
    :param workers: maps simulated at once (default: 2, or 1 on a single core).
    :raises ValueError: unknown preset.
    :raises SumoError: a SUMO tool is missing or failed (with its stderr).
    """
    check_preset(preset)
    report = progress or (lambda stage, fraction: None)
    stamp = {"preset": preset, "seed": seed, "generator_version": GENERATOR_VERSION, "format": "nuscenes"}

    spec = PRESETS[preset]
    started = time.perf_counter()
    results: list[MapResult] = []  # stays empty when the dataroot is reused

    def fill(partial: Path) -> dict:
        _LAST_RUN.clear()
        results.extend(
            simulate_town(
                preset,
                seed,
                lambda town: _nuscenes_scenes(town, spec, seed),
                report,
                sumo_home=sumo_home,
                workers=workers,
            )
        )
        scenes = _name_scenes(results)
        report("write", 0.75)
        targets = {s.name: writer.default_prediction_targets(s) for s in scenes}
        if spec.target_every_s is not None:
            targets = {s.name: thin_targets(s, targets[s.name], spec.target_every_s, seed) for s in scenes}
        writer.write_dataroot(partial, VERSION, [r.layers for r in results], scenes, targets)
        return {
            "generator": "predzoo SUMO-town",
            "version": VERSION,
            "maps": [m.map_name for m in spec.maps],
            "counts": _counts(scenes, targets),
        }

    build_dataroot(out, stamp, fill, lambda root: (root / VERSION).is_dir())
    if not results:
        report("cached", 1.0)
        return Path(out)
    report("done", 1.0)
    _LAST_RUN.update(
        seconds=time.perf_counter() - started,
        per_map={r.layers.name: r.seconds for r in results},
        fcd_rows={r.layers.name: r.fcd_rows for r in results},
    )
    return Path(out)


#: timings of the last synthesize() call in this process (kept out of the dataroot: not deterministic)
_LAST_RUN: dict = {}


def last_run_info() -> dict:
    """Wall times of the last :func:`synthesize` that generated (for the docs and the CLI)."""
    return dict(_LAST_RUN)


def _name_scenes(results: list[MapResult]) -> list[SceneRecord]:
    """Give every scene a real nuScenes name from its split, maps interleaved so a capped split keeps all maps."""
    named: list[SceneRecord] = []
    for split in SPLITS:
        per_map = [r.scenes[split] for r in results]
        ordered: list[SceneRecord] = []
        for i in range(max((len(s) for s in per_map), default=0)):
            ordered += [s[i] for s in per_map if i < len(s)]
        ordered = ordered[: SPLIT_CAPACITY[split]]
        names = writer.challenge_scene_names(split, len(ordered))
        for scene, name in zip(ordered, names, strict=True):
            scene.name = name
        named += ordered
    return named


def _counts(scenes: list[SceneRecord], targets: dict[str, list[tuple[str, int]]]) -> dict:
    from nuscenes.utils.splits import create_splits_scenes

    names = create_splits_scenes()
    train = names["train"]
    split_of = {n: "train" for n in train[200:]} | {n: "train_val" for n in train[:200]}
    split_of |= {n: "val" for n in names["val"]}
    out: dict = {s: {"scenes": 0, "samples": 0, "agents": 0} for s in SPLITS}
    for scene in scenes:
        split = split_of[scene.name]
        out[split]["scenes"] += 1
        out[split]["samples"] += len(targets[scene.name])
        out[split]["agents"] += len({key for key, _ in targets[scene.name]})  # a track is one scene's
    out["annotations"] = int(sum(len(a.poses) for s in scenes for a in s.agents))
    return out
