"""Traffic demand: a vType distribution of varied drivers and vehicles, random trips, pedestrians.

The variability a predictor has to learn comes from here: speed factors drawn per vehicle (``normc``),
driver imperfection (``sigma``), lane-change eagerness (``lcSpeedGain``/``lcAssertive``), slow and long
vehicles that others queue behind or overtake, and pedestrians that hold turning traffic at crossings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

from .network import NetSpec
from .tools import SumoTools


@dataclass(frozen=True)
class VType:
    """A SUMO vType and the nuScenes category and box size it is written with."""

    id: str
    vclass: str
    category: str
    length: float
    width: float
    height: float
    probability: float = 0.0  # share in the vehicle distribution (0 for the pedestrian type)
    attrs: dict[str, str] = field(default_factory=dict)

    def xml(self) -> str:
        attrs = {
            "id": self.id,
            "vClass": self.vclass,
            "length": f"{self.length:g}",
            "width": f"{self.width:g}",
            "height": f"{self.height:g}",
            **self.attrs,
        }
        if self.probability > 0:
            attrs["probability"] = f"{self.probability:g}"
        return "<vType " + " ".join(f"{k}={quoteattr(v)}" for k, v in attrs.items()) + "/>"


def _car(id_: str, p: float, length: float, width: float, height: float, **attrs: str) -> VType:
    return VType(id_, "passenger", "vehicle.car", length, width, height, p, attrs)


#: the vehicle mix; probabilities sum to 1. ``tau`` stays ≥ the 0.5 s step: sumo warns about a
#: reaction time shorter than its step length.
VEHICLE_TYPES: tuple[VType, ...] = (
    _car("car_calm", 0.30, 4.5, 1.8, 1.5, speedFactor="normc(0.92,0.08,0.6,1.15)", sigma="0.3",
         tau="1.4", lcSpeedGain="0.4", lcAssertive="0.8", lcKeepRight="1.5"),
    _car("car_normal", 0.28, 4.7, 1.85, 1.55, speedFactor="normc(1.0,0.1,0.7,1.3)", sigma="0.5",
         tau="1.0", lcSpeedGain="1.0", lcAssertive="1.2"),
    _car("car_eager", 0.16, 4.4, 1.8, 1.45, speedFactor="normc(1.12,0.1,0.85,1.4)", sigma="0.7",
         tau="0.8", accel="3.2", lcSpeedGain="4.0", lcAssertive="2.5", lcKeepRight="0.2", lcImpatience="0.5"),
    _car("suv", 0.10, 4.9, 2.0, 1.8, speedFactor="normc(1.0,0.1,0.7,1.3)", sigma="0.5", lcSpeedGain="1.5"),
    _car("van", 0.06, 5.4, 2.05, 2.3, accel="2.0", speedFactor="normc(0.95,0.08,0.7,1.2)", sigma="0.5"),
    VType("truck", "truck", "vehicle.truck", 8.5, 2.5, 3.3, 0.04,
          {"accel": "1.3", "decel": "4.0", "speedFactor": "normc(0.88,0.05,0.7,1.05)", "sigma": "0.4"}),
    VType("bus", "bus", "vehicle.bus.rigid", 12.0, 2.55, 3.4, 0.03,
          {"accel": "1.2", "decel": "4.0", "speedFactor": "normc(0.85,0.05,0.7,1.0)", "sigma": "0.3"}),
    VType("moto", "motorcycle", "vehicle.motorcycle", 2.2, 0.9, 1.5, 0.02,
          {"accel": "3.5", "speedFactor": "normc(1.1,0.1,0.8,1.4)", "sigma": "0.6", "lcSpeedGain": "4.0",
           "lcAssertive": "2.0"}),
    VType("bike", "bicycle", "vehicle.bicycle", 1.7, 0.65, 1.7, 0.01,
          {"speedFactor": "normc(1.0,0.15,0.6,1.4)"}),
)  # fmt: skip

PEDESTRIAN_TYPE = VType(
    "ped", "pedestrian", "human.pedestrian.adult", 0.25, 0.5, 1.75, 0.0,
    {"speedFactor": "normc(1.0,0.15,0.6,1.5)"},
)  # fmt: skip

ALL_TYPES: dict[str, VType] = {t.id: t for t in (*VEHICLE_TYPES, PEDESTRIAN_TYPE)}


def write_types(path: Path) -> Path:
    members = "\n".join("    " + t.xml() for t in VEHICLE_TYPES)
    path.write_text(
        '<additional>\n  <vTypeDistribution id="carDist">\n'
        f"{members}\n  </vTypeDistribution>\n  {PEDESTRIAN_TYPE.xml()}\n</additional>\n"
    )
    return path


def build_demand(
    tools: SumoTools, spec: NetSpec, net: Path, end_s: float, seed: int, workdir: Path
) -> list[Path]:
    """Vehicle and pedestrian routes for ``[0, end_s]``; returns the route files for sumo.

    duarouter (run by randomTrips) draws each vehicle's member type from the distribution with its own
    seed and writes the concrete vTypes into the route file, so sumo loads the route files alone.
    """
    types = write_types(workdir / "types.add.xml")
    stem = spec.map_name
    veh = workdir / f"{stem}.veh.rou.xml"
    ped = workdir / f"{stem}.ped.rou.xml"
    common = ["-n", net.name, "-b", "0", "-e", f"{end_s:g}", "--additional-files", types.name]
    tools.run(
        "randomTrips.py",
        [
            *common,
            "-o", f"{stem}.veh.trips.xml", "-r", veh.name,
            "-p", f"{spec.veh_period:g}", "--binomial", "4",
            "--fringe-factor", f"{spec.fringe_factor:g}",
            "--min-distance", "250",
            "--seed", str(seed), "--duarouter-seed", str(seed + 1),
            "--prefix", "v",
            "-t", 'type="carDist" departLane="best" departSpeed="max"',
        ],
        cwd=workdir,
    )  # fmt: skip
    tools.run(
        "randomTrips.py",
        [
            *common,
            "-o", f"{stem}.ped.trips.xml", "-r", ped.name,
            "-p", f"{spec.ped_period:g}", "--binomial", "2",
            "--seed", str(seed + 2), "--duarouter-seed", str(seed + 3),
            "--pedestrians", "--prefix", "p",
            "-t", 'type="ped"',
        ],
        cwd=workdir,
    )  # fmt: skip
    return [veh, ped]
