"""Finding and running the SUMO tools, with one error type for everything that can go wrong there."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from predzoo.errors import PredzooError


class SumoError(PredzooError, RuntimeError):
    """A SUMO tool is missing or failed; the message carries the tool's own stderr."""


def default_sumo_home() -> Path:
    """``$SUMO_HOME`` if set, else the home of the ``eclipse-sumo`` wheel."""
    env = os.environ.get("SUMO_HOME")
    if env:
        return Path(env)
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise SumoError(
            "SUMO is not installed: set SUMO_HOME or `pip install eclipse-sumo sumolib` "
            "(or `pip install predzoo[sumo]`)"
        ) from exc
    return Path(sumo.SUMO_HOME)


class SumoTools:
    """The binaries and scripts of one SUMO installation.

    Every subprocess gets ``SUMO_HOME`` set to this installation, so randomTrips' own call of duarouter
    uses the same one, and inputs are validated against its XML schemas.
    """

    def __init__(self, sumo_home: str | Path | None = None) -> None:
        self.home = Path(sumo_home) if sumo_home is not None else default_sumo_home()

    def binary(self, name: str) -> Path:
        path = self.home / "bin" / name
        if not path.is_file():
            raise SumoError(f"SUMO binary {name!r} not found at {path} (SUMO_HOME={self.home})")
        return path

    def script(self, relpath: str) -> Path:
        path = self.home / "tools" / relpath
        if not path.is_file():
            raise SumoError(f"SUMO tool {relpath!r} not found at {path} (SUMO_HOME={self.home})")
        return path

    def check(self) -> None:
        """Fail early, before any work, when a tool is missing."""
        for name in ("netgenerate", "duarouter", "sumo"):
            self.binary(name)
        self.script("randomTrips.py")

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["SUMO_HOME"] = str(self.home)
        # randomTrips finds duarouter through these; pin them to this installation
        env["DUAROUTER_BINARY"] = str(self.home / "bin" / "duarouter")
        env.pop("SUMO_BINARY", None)
        return env

    def run(self, tool: str, args: Sequence[str | Path], cwd: Path) -> None:
        """Run a binary (``sumo``, ``netgenerate``…) or a tools script (a name ending in ``.py``)."""
        cmd = [sys.executable, str(self.script(tool))] if tool.endswith(".py") else [str(self.binary(tool))]
        cmd += [str(a) for a in args]
        try:
            proc = subprocess.run(cmd, cwd=cwd, env=self.env(), capture_output=True, text=True, check=False)
        except OSError as exc:
            raise SumoError(f"{tool} could not be started: {exc}") from exc
        if proc.returncode != 0:
            msg = (proc.stderr.strip() or proc.stdout.strip())[-4000:]
            raise SumoError(f"{tool} failed (exit {proc.returncode}): {msg}\ncommand: {' '.join(cmd)}")
