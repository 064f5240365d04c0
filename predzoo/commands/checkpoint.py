"""``predzoo checkpoint convert``: rewrite a trusted old checkpoint as tensors and plain data.

predzoo reads checkpoints with ``torch.load(weights_only=True)``, so a file that pickled Python objects
(a run config as a dataclass, numpy scalars) is refused rather than unpickled. Converting it unpickles it
once, which runs whatever code it names; the command does so only when told ``--trust-pickle``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from predzoo.errors import CheckpointError

console = Console()

CONVERT_HELP = (
    "rewrite an old checkpoint as tensors and plain data, which predzoo loads without running code. "
    "WARNING: this unpickles OLD, which runs any code the file names; use it only on a file whose "
    "origin you trust"
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    ckpt = sub.add_parser("checkpoint", help="checkpoint tools: convert an old pickled checkpoint")
    actions = ckpt.add_subparsers(dest="action", metavar="ACTION", required=True)
    convert = actions.add_parser("convert", help=CONVERT_HELP, description=CONVERT_HELP)
    convert.add_argument("old", type=Path, help="the checkpoint to convert (best.pt, last.pt)")
    convert.add_argument(
        "--out", type=Path, required=True, help="the converted file (may be OLD itself, replaced in place)"
    )
    convert.add_argument(
        "--trust-pickle",
        action="store_true",
        help="confirm that OLD comes from a trusted source: converting it runs the code it holds",
    )
    convert.set_defaults(func=convert_command)


def convert_command(args: argparse.Namespace) -> int:
    from predzoo.checkpoints import convert_checkpoint

    if not args.trust_pickle:
        raise CheckpointError(
            f"converting {args.old} unpickles it, which runs any code the file names; pass"
            " --trust-pickle if you trust where it came from"
        )
    if args.out.exists() and args.out.resolve() != args.old.resolve():
        raise CheckpointError(f"--out {args.out} exists; pick a new file, or OLD itself to replace it")
    ckpt = convert_checkpoint(args.old, args.out)
    console.print(
        f"wrote {args.out}: epoch {ckpt.get('epoch', '?')} of {ckpt['run'].get('encoder')}"
        f"+{ckpt['run'].get('decoder')}, tensors and plain data only",
        soft_wrap=True,
        highlight=False,
    )
    return 0
