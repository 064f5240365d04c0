"""Running sumo and reading its floating-car data (FCD) into flat numpy arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .tools import SumoError, SumoTools

STEP_S = 0.5  # SUMO step = the 2 Hz of nuScenes samples, so every step is a sample


@dataclass
class Fcd:
    """Every pose of every agent, one row per (agent, step); SUMO coordinates, raw FCD values."""

    frame: np.ndarray  # (R,) int64 step index (time / step)
    agent: np.ndarray  # (R,) int64 index into ``ids``
    x: np.ndarray  # (R,) float64 front-bumper centre (vehicles) or position (persons)
    y: np.ndarray
    angle: np.ndarray  # (R,) degrees, navigational (0 = +y, clockwise)
    speed: np.ndarray  # (R,) m/s
    ids: np.ndarray  # (N,) str SUMO ids
    types: np.ndarray  # (N,) str vType id of each agent


def run_sumo(
    tools: SumoTools,
    net: Path,
    routes: list[Path],
    end_s: float,
    record_from_s: float,
    seed: int,
    workdir: Path,
    stem: str,
    step_s: float = STEP_S,
) -> Path:
    """Simulate ``[0, end_s]`` and write FCD (CSV) from ``record_from_s`` on; returns the FCD path.

    ``step_s`` is SUMO's step and the FCD period: 0.5 s gives nuScenes' 2 Hz samples, 0.1 s AV2's 10 Hz.
    """
    fcd = workdir / f"{stem}.fcd.csv"
    tools.run(
        "sumo",
        [
            "-n", net.name, "-r", ",".join(r.name for r in routes),
            "--begin", "0", "--end", f"{end_s:g}", "--step-length", f"{step_s:g}",
            "--seed", str(seed),
            # lane changes take time: the vehicle drifts across instead of jumping 3.2 m in one step
            "--lanechange.duration", "3",
            # unblock the rare gridlock; a teleport shows up as a gap, which splits the track
            "--time-to-teleport", "120",
            "--collision.action", "warn",
            "--fcd-output", fcd.name, "--output.column-header", "plain",
            "--fcd-output.attributes", "x,y,angle,type,speed",
            "--device.fcd.begin", f"{record_from_s:g}",
            "--no-step-log", "--no-warnings",
        ],
        cwd=workdir,
    )  # fmt: skip
    return fcd


def read_fcd(path: Path, step_s: float = STEP_S) -> Fcd:
    """Parse sumo's CSV FCD with numpy's C reader (a few hundred ms per million rows); frames count steps
    of ``step_s`` seconds."""
    with open(path) as f:
        header = f.readline().strip().split(";")
    need = ("time", "id", "x", "y", "angle", "type", "speed")
    missing = [c for c in need if c not in header]
    if missing:
        raise SumoError(f"FCD file {path} lacks columns {missing} (header: {header})")
    col = {c: header.index(c) for c in need}
    try:
        num = np.loadtxt(
            path,
            delimiter=";",
            skiprows=1,
            usecols=(col["time"], col["x"], col["y"], col["angle"], col["speed"]),
            dtype=np.float64,
            ndmin=2,
        )
        txt = np.loadtxt(
            path, delimiter=";", skiprows=1, usecols=(col["id"], col["type"]), dtype=str, ndmin=2
        )
    except ValueError as exc:
        raise SumoError(f"could not parse FCD file {path}: {exc}") from exc
    ids, agent = np.unique(txt[:, 0], return_inverse=True)
    types = np.empty(len(ids), dtype=txt.dtype)
    types[agent] = txt[:, 1]
    return Fcd(
        frame=np.rint(num[:, 0] / step_s).astype(np.int64),
        agent=agent.astype(np.int64),
        x=num[:, 1],
        y=num[:, 2],
        angle=num[:, 3],
        speed=num[:, 4],
        ids=ids,
        types=types,
    )
