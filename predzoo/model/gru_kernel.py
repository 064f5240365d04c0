"""The packed GRU scan compiled for the CPU (``gru_scan.cpp``), built on first use, and the switch to it.

Why: the eager scan of :mod:`predzoo.model.gru` runs about a dozen small elementwise kernels per time
step, forward and backward, which eager PyTorch cannot fuse; the compiled scan does each step's gate
arithmetic in one loop (split over rows by ``at::parallel_for``; the matrix products stay ATen's). On
SUMO-town quick's 32-target batch that makes the encoder 14–17 % and a training step 5–12 % faster, at
1 or 2 threads (``benchmarks/RESULTS.md``, "Issue 10, seventh pass"). Off the CPU the encoder uses
``nn.GRU``.

The first process that needs it builds it with :func:`torch.utils.cpp_extension.load` (about 30 s, with a
C++ compiler and ninja; a line on stderr says so); later ones load it from torch's extension cache
(``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``). The build's name carries the
machine's architecture, the instruction set it was compiled for, the Python and torch versions and a
digest of the source, so machines sharing a cache never take each other's builds, and a changed source
is built (and announced) afresh. A failed build leaves a note there that spares later processes the
same failure.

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
#: left in the build folder by a failed build, with the reason
FAILED_NOTE = "predzoo-build-failed.txt"
#: a build lock older than this is a dead builder's (a build takes ~30 s)
STALE_LOCK_S = 600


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
    """The module and ``""``, or ``None`` and why the build failed (kept: a process tries once)."""
    try:
        from torch.utils.cpp_extension import _get_build_directory, load

        name, cflags, ldflags = build_flags()
        folder = Path(_get_build_directory(name, verbose=False))
        failed = folder / FAILED_NOTE
        if failed.exists() and not retry:
            return None, failed.read_text().strip() + f" (an earlier build; {ENV}=compiled tries again)"
        _clear_stale_lock(folder)
        if not any(folder.glob(f"{name}*.so")):
            print(
                f"predzoo: compiling the CPU GRU scan for this machine once ({name}, ~30 s)", file=sys.stderr
            )
        try:
            with _ninja_on_path():
                module = load(name, [str(SOURCE)], extra_cflags=cflags, extra_ldflags=ldflags, verbose=False)
        except Exception as exc:
            reason = _reason(exc)
            with contextlib.suppress(OSError):
                failed.write_text(reason + "\n")
            return None, reason
        failed.unlink(missing_ok=True)
        return module, ""
    except Exception as exc:  # no setuptools, no source file, an unwritable cache: the eager scan serves
        return None, _reason(exc)


def _reason(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[-1] if lines else ''}"


def _clear_stale_lock(folder: Path) -> None:
    """Remove torch's build lock if its builder died: torch waits on it forever, and a build takes a
    minute at most, so a lock older than ``STALE_LOCK_S`` is a dead process's."""
    lock = folder / "lock"
    with contextlib.suppress(OSError):
        if time.time() - lock.stat().st_mtime > STALE_LOCK_S:
            lock.unlink()
            print(f"predzoo: removed a stale build lock ({lock})", file=sys.stderr)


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
        f"a training step 5–12 % slower. It needs a C++ compiler and ninja; set {ENV}=eager to silence this.",
        RuntimeWarning,
        stacklevel=3,
    )
