"""The presets: which networks, how much traffic, how long, how many scenes per split."""

from __future__ import annotations

from dataclasses import dataclass

from .network import NetSpec

SPLITS: tuple[str, ...] = ("train", "train_val", "val")
#: scenes the devkit's prediction split can hold (nuScenes v1.0-trainval: train[200:], train[:200], val)
SPLIT_CAPACITY: dict[str, int] = {"train": 500, "train_val": 200, "val": 150}


@dataclass(frozen=True)
class Preset:
    """How big a SUMO-town to make.

    Every map is simulated once; after ``warmup_s`` (the network fills up) the simulated time is cut into
    one window per split, train first, then train_val, then val, ``split_gap_s`` apart. So the splits are
    disjoint in time on every map and val is never a copy of train. Each window holds ``slots[split]``
    time slots of one 20 s scene each, with up to ``egos_per_slot`` egos per slot at least
    ``ego_separation_m`` apart. ``target_every_s`` thins the prediction targets to one per agent per that
    many seconds (:mod:`.targets`); None keeps every target the challenge's rule allows.
    """

    name: str
    maps: tuple[NetSpec, ...]
    slots: dict[str, int]  # per map and split
    warmup_s: float = 150.0
    egos_per_slot: int = 3
    ego_separation_m: float = 180.0
    agent_radius_m: float = 90.0  # annotate every agent within this distance of the ego
    split_gap_s: float = 10.0
    slot_s: float = 21.0  # 20 s scene + 1 s so consecutive scenes share no sample
    target_every_s: float | None = None

    def end_s(self) -> float:
        total = sum(self.slots[s] for s in SPLITS) * self.slot_s + (len(SPLITS) - 1) * self.split_gap_s
        return self.warmup_s + total + 2.0

    def slot_starts(self) -> dict[str, list[float]]:
        """Start time (s) of every slot, per split."""
        t = self.warmup_s
        out: dict[str, list[float]] = {}
        for split in SPLITS:
            out[split] = [t + i * self.slot_s for i in range(self.slots[split])]
            t += self.slots[split] * self.slot_s + self.split_gap_s
        return out


# --- networks (netgenerate options on top of network.SHARED_OPTIONS) -------------------------------------

#: Boston: a Manhattan grid, 2 lanes each way, left-turn pockets, dead-end stubs as entries and exits.
BOSTON_GRID = NetSpec(
    map_name="boston-seaport",
    kind="grid",
    options=(
        "--grid.x-number", "6", "--grid.y-number", "5",
        "--grid.x-length", "130", "--grid.y-length", "110",
        "--grid.attach-length", "60",
        "-L", "2", "--turn-lanes", "1", "--turn-lanes.length", "30",
    ),
    veh_period=0.55,
    ped_period=1.6,
    fringe_factor=5,
)  # fmt: skip

#: One-north: a spider web — radial arms and ring roads meeting at angles other than 90°.
ONENORTH_SPIDER = NetSpec(
    map_name="singapore-onenorth",
    kind="spider",
    options=(
        "--spider.arm-number", "6", "--spider.circle-number", "4",
        "--spider.space-radius", "90", "--spider.omit-center",
        "-L", "2", "--turn-lanes", "1", "--turn-lanes.length", "25",
    ),
    veh_period=0.6,
    ped_period=1.8,
    fringe_factor=5,
)  # fmt: skip

#: Holland Village: a random network, irregular junction angles, a mix of 1- and 2-lane roads.
HOLLAND_RANDOM = NetSpec(
    map_name="singapore-hollandvillage",
    kind="rand",
    options=(
        "--rand.iterations", "45", "--rand.min-distance", "90", "--rand.max-distance", "170",
        "--rand.min-angle", "50",
        "-L", "2", "--random-lanenumber", "--turn-lanes", "1", "--turn-lanes.length", "25",
    ),
    veh_period=0.85,
    ped_period=1.8,
    fringe_factor=3,
)  # fmt: skip

#: Queenstown: long blocks on 3-lane arterials, faster roads, longer turn pockets.
QUEENSTOWN_ARTERIAL = NetSpec(
    map_name="singapore-queenstown",
    kind="grid",
    options=(
        "--grid.x-number", "4", "--grid.y-number", "6",
        "--grid.x-length", "200", "--grid.y-length", "100",
        "--grid.attach-length", "80",
        "-L", "3", "--default.speed", "15.28", "--sidewalks.guess.max-speed", "16",
        "--turn-lanes", "1", "--turn-lanes.length", "40",
    ),
    veh_period=0.5,
    ped_period=1.8,
    fringe_factor=5,
)  # fmt: skip

#: for unit tests only: a 3 x 3 grid, enough for every layer and a few scenes.
TINY_GRID = NetSpec(
    map_name="boston-seaport",
    kind="grid",
    options=("--grid.number", "3", "--grid.length", "110", "-L", "2", "--turn-lanes", "1"),
    veh_period=1.2,
    ped_period=3.0,
)  # fmt: skip

PRESETS: dict[str, Preset] = {
    # first run and CI: two maps, small
    "quick": Preset(
        name="quick",
        maps=(BOSTON_GRID, ONENORTH_SPIDER),
        slots={"train": 4, "train_val": 1, "val": 2},
        warmup_s=120.0,
    ),
    # all four maps, as much as the devkit's split can hold
    "full": Preset(
        name="full",
        maps=(BOSTON_GRID, ONENORTH_SPIDER, HOLLAND_RANDOM, QUEENSTOWN_ARTERIAL),
        slots={"train": 20, "train_val": 8, "val": 10},
        warmup_s=200.0,
    ),
    # the leaderboard's: full's 240 / 96 / 120 scenes, one target per agent and scene (a scene lasts 20 s),
    # so an epoch costs about what quick's does while the test split holds ten times its scenes
    "leaderboard": Preset(
        name="leaderboard",
        maps=(BOSTON_GRID, ONENORTH_SPIDER, HOLLAND_RANDOM, QUEENSTOWN_ARTERIAL),
        slots={"train": 20, "train_val": 8, "val": 10},
        warmup_s=200.0,
        target_every_s=20.0,
    ),
    # unit tests: one small map, a few scenes
    "tiny": Preset(
        name="tiny",
        maps=(TINY_GRID,),
        slots={"train": 2, "train_val": 1, "val": 1},
        warmup_s=60.0,
        egos_per_slot=2,
        ego_separation_m=60.0,
    ),
}
