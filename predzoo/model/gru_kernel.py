"""The packed GRU scan compiled for the CPU (``gru_scan.cpp``), built on first use, and the switch to it.

Why: the eager scan of :mod:`predzoo.model.gru` runs about a dozen small elementwise kernels per time
step, forward and backward, which eager PyTorch cannot fuse; the compiled scan does each step's gate
arithmetic in one loop (split over rows by ``at::parallel_for``; the matrix products stay ATen's). On
SUMO-town quick's 32-target batch that makes the encoder 14–17 % and a training step 5–12 % faster, at
1 or 2 threads (``benchmarks/RESULTS.md``, "Issue 10, seventh pass"). Off the CPU the encoder uses
``nn.GRU``.

The first process that needs it builds it with :func:`torch.utils.cpp_extension.load` (under a minute,
with a C++ compiler and ninja; a line on stderr says so); later ones load it from torch's extension cache
(``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``). The build's name carries the
machine's architecture, the instruction set it was compiled for, the Python and torch versions and a
digest of the source, so machines sharing a cache never take each other's builds, and a changed source
is built (and announced) afresh. Processes take turns on a build folder under a lock of predzoo's own,
which also clears the lock of a builder that died. A failed build leaves a note there that spares later
processes the same failure, until the compiler or ninja changes, a day passes, or ``compiled`` asks.

``PREDZOO_GRU_SCAN`` chooses: ``auto`` (the default: compiled where it builds, else the eager scan with
one warning), ``compiled`` (an error where it cannot be built), ``eager``.

Both scans do the same arithmetic, so they agree to float rounding (~1e-7), not bit for bit: like a
change of thread count, a machine without a compiler can give a run's metrics different low digits.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
import re
import shutil
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import torch

from predzoo.errors import SettingError, did_you_mean

ENV = "PREDZOO_GRU_SCAN"
CHOICES = ("auto", "compiled", "eager")
SOURCE = Path(__file__).with_name("gru_scan.cpp")
#: left in the build folder by a failed build: the toolchain it ran, then torch's report
FAILED_NOTE = "predzoo-build-failed.txt"
#: a failure note older than this is tried again: the failure may have passed (a full disk, say)
NOTE_TTL_S = 24 * 3600
#: predzoo's own lock file in the build folder (see ``_exclusive``)
GUARD = "predzoo-build.lock"
#: what the first build takes, for the line that announces it (measured: 30-55 s on 2 cores)
BUILD_TIME = "under a minute"


def choice() -> str:
    """The scan ``PREDZOO_GRU_SCAN`` asks for (``auto`` when unset)."""
    value = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if value not in CHOICES:
        raise SettingError(
            f"{ENV}={value!r}: expected one of {', '.join(CHOICES)}{did_you_mean(value, CHOICES)}"
        )
    return value


def compiled_scan() -> ModuleType | None:
    """The compiled scan's module, or ``None`` where the eager scan should run (by choice, or because
    the build failed under ``auto``).

    A process tries the build once, and a failed build leaves a note in its build folder, so that later
    processes under ``auto`` go straight to the eager scan instead of paying for the same failure;
    ``compiled`` ignores the note and tries again (after installing a compiler, say).
    """
    wanted = choice()
    if wanted == "eager":
        return None
    module, error = _built(retry=wanted == "compiled")
    if module is None and wanted == "compiled":
        raise RuntimeError(f"{ENV}=compiled, but the compiled GRU scan could not be built: {error}")
    if module is None:
        _warn_once(error)
    return module


def build_flags() -> tuple[str, list[str], list[str]]:
    """The build's name, compile flags and link flags for this machine, Python and torch.

    No ``-ffast-math``: the source declares glibc's vector ``expf`` (libmvec) itself, and GCC then needs
    only ``-fno-math-errno`` and ``-fno-trapping-math`` (neither changes a result) to vectorise the gate
    loops (see ``gru_scan.cpp``).
    """
    cflags, ldflags, isa = ["-O3", "-fno-math-errno", "-fno-trapping-math"], [], "generic"
    machine = platform.machine().lower() or "unknown"
    x86 = machine in ("x86_64", "amd64")
    if x86 and torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        cflags += ["-mavx2", "-mfma"]
        isa = "avx2"
    if x86 and sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        ldflags.append("-lmvec")  # the vector expf the source declares on x86-64 glibc only
    source = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:10]
    parts = (machine, isa, sys.implementation.cache_tag or "py", f"torch{torch.__version__}", source)
    name = re.sub(
        r"[^0-9A-Za-z]+", "_", "_".join(("predzoo_gru_scan", *parts))
    )  # a C identifier: the module's
    return name, cflags, ldflags


@functools.cache
def _built(retry: bool = False) -> tuple[ModuleType | None, str]:
    """The module and ``""``, or ``None`` and why the build failed (kept: a process tries once).

    An existing build is always loaded. Without one, a failure note from the same toolchain, less than
    ``NOTE_TTL_S`` old, stands for the build unless ``retry``.
    """
    try:
        name, cflags, ldflags = build_flags()
        folder = build_folder(name)
        with _ninja_on_path(), _exclusive(folder):
            built = any(folder.glob(f"{name}*.so"))
            if not built and not retry and (earlier := _earlier_failure(folder / FAILED_NOTE)):
                return None, earlier
            if not built:
                print(
                    f"predzoo: compiling the CPU GRU scan for this machine once ({name}, {BUILD_TIME})",
                    file=sys.stderr,
                )
            return _load(name, cflags, ldflags, folder / FAILED_NOTE)
    except Exception as exc:  # no setuptools, no source file, an unwritable cache: the eager scan serves
        return None, _reason(str(exc), type(exc).__name__)


def build_folder(name: str) -> Path:
    """Where torch builds and caches ``name`` (under ``TORCH_EXTENSIONS_DIR``); the notes and locks of
    this module live there too."""
    from torch.utils.cpp_extension import _get_build_directory  # private: any failure falls back to eager

    return Path(_get_build_directory(name, verbose=False))


def _load(name: str, cflags: list[str], ldflags: list[str], note: Path) -> tuple[ModuleType | None, str]:
    """Build (or load) through torch; a failure writes ``note``: the toolchain, then torch's whole report."""
    from torch.utils.cpp_extension import load

    try:
        module = load(name, [str(SOURCE)], extra_cflags=cflags, extra_ldflags=ldflags, verbose=False)
    except Exception as exc:
        with contextlib.suppress(OSError):
            note.write_text(f"{_toolchain()}\n{type(exc).__name__}\n{exc}\n")
        return None, _reason(str(exc), type(exc).__name__)
    note.unlink(missing_ok=True)
    return module, ""


def _earlier_failure(note: Path) -> str:
    """Why an earlier build failed, if ``note`` says so for this toolchain and is recent; else ``""``."""
    try:
        toolchain, kind, report = [*note.read_text().split("\n", 2), "", ""][:3]
        age = time.time() - note.stat().st_mtime
    except OSError:
        return ""
    if toolchain != _toolchain() or age > NOTE_TTL_S:
        return ""  # a compiler or ninja installed or changed since, or a failure that may have passed
    return f"{_reason(report, kind)} (an earlier build, {note}; {ENV}=compiled tries again)"


def _toolchain() -> str:
    """The compiler and ninja a build would run, each with its file's modification time: installing or
    upgrading either changes this line, and makes a failure note stale."""
    tools = []
    for tool in (os.environ.get("CXX", "c++"), "ninja"):
        found = shutil.which(tool)
        try:
            real = os.path.realpath(found) if found else ""
            tools.append(f"{tool}={real}@{int(os.stat(real).st_mtime)}" if real else f"{tool}=missing")
        except OSError:
            tools.append(f"{tool}=missing")
    return " ".join(tools)


#: a line of a build's report that says what went wrong
_TELLING = re.compile(
    r"error:|not found|no such file|cannot find|undefined reference|permission denied", re.I
)


def _reason(report: str, kind: str) -> str:
    """One line of a build's report: its first compiler or linker error, else its last line (torch's
    report ends with ninja's "build stopped: subcommand failed", which says nothing)."""
    lines = [line.strip() for line in report.splitlines() if line.strip()]
    telling = next((line for line in lines if _TELLING.search(line)), None)
    return f"{kind}: {telling or (lines[-1] if lines else '')}"


@contextlib.contextmanager
def _exclusive(folder: Path) -> Iterator[None]:
    """Hold predzoo's own lock on ``folder`` (``fcntl.flock``, which the kernel releases when its holder
    dies) while building or loading, so that processes take turns. Every predzoo process builds only
    under it, so a torch ``lock`` file found while holding it is a dead builder's: torch would wait on it
    forever, so it is removed. Where ``fcntl`` is missing (Windows), only torch's own lock serves.
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / GUARD, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            dead = folder / "lock"
            if dead.exists():
                dead.unlink(missing_ok=True)
                print(f"predzoo: removed the lock of a build that died ({dead})", file=sys.stderr)
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def _ninja_on_path() -> Iterator[None]:
    """torch runs ``ninja`` from ``PATH``; a virtualenv's own (the ``ninja`` dependency) is not on it when
    its ``predzoo`` is run without activating it, so lend its folder for the build."""
    before = os.environ.get("PATH")
    try:
        import ninja

        folder = ninja.BIN_DIR if shutil.which("ninja") is None else ""
    except ImportError:
        folder = ""
    if folder:
        os.environ["PATH"] = os.pathsep.join([folder, *([before] if before else [])])
    try:
        yield
    finally:
        if folder and before is None:
            del os.environ["PATH"]
        elif folder:
            os.environ["PATH"] = before


@functools.cache
def _warn_once(reason: str) -> None:
    warnings.warn(
        f"predzoo: the compiled GRU scan could not be built ({reason}); the eager scan runs instead, "
        f"a training step slower. It needs a C++ compiler and ninja; set {ENV}=eager to silence this.",
        RuntimeWarning,
        stacklevel=3,
    )
