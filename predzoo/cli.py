"""The ``predzoo`` command line: one sub-command a module under :mod:`predzoo.commands`.

An error the user can cause (a bad name, a missing file, a corrupt cache, a full disk) is one line on
stderr and exit status 1; ``--debug`` or ``PREDZOO_DEBUG=1`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shlex
import sys
from collections.abc import Sequence

from rich.console import Console

from predzoo import __version__
from predzoo.errors import PredzooError

#: sub-command modules; each defines ``add_parser(subparsers)`` which sets ``func`` on its parser.
COMMAND_MODULES = (
    "predzoo.commands.data",
    "predzoo.commands.plugins",
    "predzoo.commands.run",
    "predzoo.commands.evaluate",
    "predzoo.commands.leaderboard",
)

err_console = Console(stderr=True)
DEBUG_ENV = "PREDZOO_DEBUG"


def _debug(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="predzoo", description=__doc__)
    parser.add_argument("--version", action="version", version=f"predzoo {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help=f"show tracebacks instead of one-line errors (or {DEBUG_ENV}=1)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # a command not written yet
                continue
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["predzoo", *(sys.argv[1:] if argv is None else argv)])
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (PredzooError, OSError) as exc:
        if _debug(args):
            raise
        err_console.print(f"[bold red]error:[/] {_message(exc)}", soft_wrap=True, highlight=False)
        return 1
    except KeyboardInterrupt:
        err_console.print("[yellow]interrupted[/]; finished work is kept, rerun to resume")
        return 130


def _message(exc: BaseException) -> str:
    if isinstance(exc, OSError) and not isinstance(exc, PredzooError) and exc.filename:
        return f"{exc.strerror or exc}: {exc.filename}"
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
