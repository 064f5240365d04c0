"""The packed GRU scan compiled for the CPU (``gru_scan.cpp``), built on first use, and the switch to it.

Why: the eager scan of :mod:`predzoo.model.gru` runs about a dozen small elementwise kernels per time
step, forward and backward, which eager PyTorch cannot fuse; the compiled scan does each step's gate
arithmetic in one loop (split over rows by ``at::parallel_for``; the matrix products stay ATen's). On
SUMO-town quick's 32-target batch that makes the encoder 14–17 % and a training step 5–12 % faster, at
1 or 2 threads (``benchmarks/RESULTS.md``, "Issue 10, seventh pass"). Off the CPU the encoder uses
``nn.GRU``.

The first process that needs it builds it with :func:`torch.utils.cpp_extension.load` (about 30 s, with a
C++ compiler and ninja; a line on stderr says so); later ones load it from torch's extension cache
(``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``). The build's name carries the torch
version, the instruction set it was compiled for and a digest of the source, so a shared cache never
hands a machine code it cannot run, and a changed source is built (and announced) afresh.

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
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import torch

ENV = "PREDZOO_GRU_SCAN"
CHOICES = ("auto", "compiled", "eager")
SOURCE = Path(__file__).with_name("gru_scan.cpp")


def choice() -> str:
    """The scan ``PREDZOO_GRU_SCAN`` asks for (``auto`` when unset)."""
    value = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if value not in CHOICES:
        raise ValueError(f"{ENV}={value!r}: expected one of {', '.join(CHOICES)}")
    return value


def compiled_scan() -> ModuleType | None:
    """The compiled scan's module, or ``None`` where the eager scan should run (by choice, or because
    the build failed under ``auto``). A process tries the build once."""
    wanted = choice()
    if wanted == "eager":
        return None
    module, error = _built()
    if module is None and wanted == "compiled":
        raise RuntimeError(f"{ENV}=compiled, but the compiled GRU scan could not be built: {error}")
    if module is None:
        _warn_once(error)
    return module


def build_flags() -> tuple[str, list[str], list[str]]:
    """The build's name, compile flags and link flags for this machine and torch.

    No ``-ffast-math``: the source declares glibc's vector ``expf`` (libmvec) itself, and GCC then needs
    only ``-fno-math-errno`` and ``-fno-trapping-math`` (neither changes a result) to vectorise the gate
    loops (see ``gru_scan.cpp``).
    """
    cflags, ldflags, isa = ["-O3", "-fno-math-errno", "-fno-trapping-math"], [], "generic"
    if platform.machine().lower() in ("x86_64", "amd64") and torch.backends.cpu.get_cpu_capability() in (
        "AVX2",
        "AVX512",
    ):
        cflags += ["-mavx2", "-mfma"]
        isa = "avx2"
    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        ldflags.append("-lmvec")
    version = re.sub(r"[^0-9A-Za-z]+", "_", torch.__version__)
    source = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:10]
    return f"predzoo_gru_scan_{isa}_torch{version}_{source}", cflags, ldflags


@functools.cache
def _built() -> tuple[ModuleType | None, str]:
    """The module and ``""``, or ``None`` and why the build failed (kept: a process tries once)."""
    from torch.utils.cpp_extension import load

    name, cflags, ldflags = build_flags()
    try:
        if not _cached(name):
            print(
                f"predzoo: compiling the CPU GRU scan for this machine once ({name}, ~30 s)", file=sys.stderr
            )
        with _ninja_on_path():
            return load(name, [str(SOURCE)], extra_cflags=cflags, extra_ldflags=ldflags, verbose=False), ""
    except Exception as exc:  # no compiler, no ninja, a failed build: the eager scan serves
        lines = str(exc).strip().splitlines()
        return None, f"{type(exc).__name__}: {lines[-1] if lines else ''}"


@contextlib.contextmanager
def _ninja_on_path() -> Iterator[None]:
    """torch runs ``ninja`` from ``PATH``; a virtualenv's own (the ``ninja`` dependency) is not on it when
    its ``predzoo`` is run without activating it, so lend its folder for the build."""
    before = os.environ.get("PATH", "")
    if shutil.which("ninja") is None:
        try:
            import ninja
        except ImportError:
            pass
        else:
            os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, before])
    try:
        yield
    finally:
        os.environ["PATH"] = before


def _cached(name: str) -> bool:
    """Whether torch's extension cache already holds a build of ``name`` (then no compile message)."""
    from torch.utils.cpp_extension import _get_build_directory  # private, hence the guard

    try:
        return any(Path(_get_build_directory(name, verbose=False)).glob(f"{name}*.so"))
    except Exception:
        return False


@functools.cache
def _warn_once(reason: str) -> None:
    warnings.warn(
        f"predzoo: the compiled GRU scan could not be built ({reason}); the eager scan runs instead, "
        f"a training step 5–12 % slower. It needs a C++ compiler and ninja; set {ENV}=eager to silence this.",
        RuntimeWarning,
        stacklevel=3,
    )
