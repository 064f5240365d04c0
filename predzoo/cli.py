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
import warnings
from collections.abc import Sequence
from typing import Any

from rich.console import Console
from rich.markup import escape

from predzoo import __version__
from predzoo.errors import PredzooError

#: sub-command modules; each defines ``add_parser(subparsers)`` which sets ``func`` on its parser.
COMMAND_MODULES = (
    "predzoo.commands.data",
    "predzoo.commands.plugins",
    "predzoo.commands.run",
    "predzoo.commands.evaluate",
    "predzoo.commands.leaderboard",
    "predzoo.commands.checkpoint",
    "predzoo.commands.models",
)

err_console = Console(stderr=True)
DEBUG_ENV = "PREDZOO_DEBUG"


def _debug(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="predzoo",
        description="predzoo: a plug-in zoo of lane-graph trajectory predictors (PGP and its ablations).",
    )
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
    if not _debug(args):
        warnings.showwarning = _show_warning
    try:
        return int(args.func(args) or 0)
    except (PredzooError, OSError) as exc:
        if _debug(args):
            raise
        err_console.print(f"[bold red]error:[/] {escape(_message(exc))}", soft_wrap=True, highlight=False)
        return 1
    except KeyboardInterrupt:
        resume = f", resume with: {escape(resume_command(args))}" if _resumable(args) else ""
        err_console.print(
            f"[yellow]interrupted[/]; finished work is kept{resume}",
            soft_wrap=True,
            highlight=False,
        )
        return 130


def _resumable(args: argparse.Namespace) -> bool:
    """Whether rerunning the command continues work (training, preparing, a sweep), not just repeats it."""
    return args.command in ("run", "train", "leaderboard", "data")


def resume_command(args: argparse.Namespace) -> str:
    """The command that continues an interrupted one: the same command, with ``--resume`` where the
    command has that flag (``run``, ``train``), since a plain rerun of those refuses to overwrite."""
    line = args.command_line
    if hasattr(args, "resume") and not args.resume:
        line = f"{line} --resume"
    return line


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: Any = None,
) -> None:
    """predzoo's own warnings (a plugin that failed to load, a clash of names) as one line on stderr;
    everything else as Python prints it."""
    if category.__module__.startswith("predzoo"):
        err_console.print(f"[yellow]warning:[/] {escape(str(message))}", soft_wrap=True, highlight=False)
    else:
        _python_show_warning(message, category, filename, lineno, file, line)


_python_show_warning = warnings.showwarning


def _message(exc: BaseException) -> str:
    if isinstance(exc, OSError) and not isinstance(exc, PredzooError) and exc.filename:
        return f"{exc.strerror or exc}: {exc.filename}"
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
