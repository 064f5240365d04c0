"""``python -m predzoo.synth.sumo_town``: simulate SUMO-town and report its realism figures (``synth`` is
also ``predzoo data synth``)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

from .presets import PRESETS
from .tools import SumoError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m predzoo.synth.sumo_town", description="SUMO-town, the default dataset"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    synth = sub.add_parser("synth", help="generate the SUMO-town dataroot (reused if already complete)")
    synth.add_argument("--out", required=True, help="dataroot folder to create")
    synth.add_argument("--preset", default="quick", choices=sorted(PRESETS), help="size (default: quick)")
    synth.add_argument("--seed", type=int, default=0, help="seed of every SUMO tool (default: 0)")
    synth.add_argument(
        "--sumo-home", default=None, help="SUMO installation (default: $SUMO_HOME or the wheel)"
    )
    synth.add_argument("--report", action="store_true", help="print the realism report afterwards")
    report = sub.add_parser("report", help="print the realism figures of a dataroot")
    report.add_argument("dataroot")
    report.add_argument("--version", default="v1.0-trainval")
    report.add_argument("--json", action="store_true", help="print JSON instead of text")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 SUMO failure, 2 usage)."""
    from .realism import format_report, realism_report
    from .synth import last_run_info, read_stamp, synthesize

    args = build_parser().parse_args(argv)
    if args.command == "synth":

        def progress(stage: str, fraction: float) -> None:
            print(f"[{fraction:5.0%}] {stage}", file=sys.stderr)

        t = time.perf_counter()
        try:
            root = synthesize(args.out, args.preset, args.seed, progress, sumo_home=args.sumo_home)
        except SumoError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        stamp = read_stamp(root) or {}
        info = last_run_info()
        print(f"dataroot: {root} ({time.perf_counter() - t:.1f} s)")
        print("counts: " + json.dumps(stamp.get("counts", {}), sort_keys=True))
        if info.get("per_map"):
            for name, sec in info["per_map"].items():
                print(f"  {name}: " + ", ".join(f"{k} {v:.1f} s" for k, v in sec.items()))
        if args.report:
            print(format_report(realism_report(root)))
        return 0
    rep = realism_report(args.dataroot, args.version)
    print(json.dumps(rep, indent=2, sort_keys=True) if args.json else format_report(rep))
    return 0 if all(rep["checks"].values()) else 1
