"""The fused decoder's native kernels (kernels.cpp), built for the CPU this process runs on.

``load()`` compiles kernels.cpp with ``-march=native`` the first time on a machine (about a
minute: torch.utils.cpp_extension, g++ and ninja; scripts/setup.sh does it once) and imports
the cached build afterwards (``$STARNETD_NATIVE_DIR``, default ``~/.cache/starnetd/native``).
The build's name carries a digest of the CPU's flags, the compiler flags, torch's and Python's
versions and the source, so a build made on another CPU kind (the machines here change between
AVX2 and AVX-512 with AMX) is never loaded: the compiler's own detection of the CPU is the
feature detection. Where no build is possible ``load()`` raises NativeUnavailable with the
reason, and the fused rollout runs its ATen path (``EngineConfig.decoder_kernels``: "auto"
falls back, "native" refuses to start). The daemon resolves this at start-up, before its
workers: a first build takes a minute.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import logging
import os
import sys
import sysconfig
import threading
import time
from pathlib import Path
from types import ModuleType

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("kernels.cpp")
# -O3 for the vectoriser; -march=native: the instructions of this CPU (what makes the build
# CPU-specific); no errno and no trapping maths: without them GCC keeps the clamps as branches
# and the loops scalar on AVX2 (measured: an LSTM cell's activation of 200 rows 985 us scalar,
# 190 vectorised); 512-bit vectors where there are any (GCC's default is 256: 162 vs 113 us)
CFLAGS = (
    "-O3",
    "-march=native",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-mprefer-vector-width=512",
    # at::parallel_for splits work only in code built with OpenMP (ATen/ParallelOpenMP.h:
    # without _OPENMP it runs the whole range on the calling thread; measured, a 2000-row GEMM
    # took as long with 2 threads as with 1); also the kernels' `omp simd` reductions
    "-fopenmp",
)
# the runtime is torch's own libgomp.so.1: loaded with torch, before the kernels, it is the one
# the kernels' libgomp.so.1 resolves to (one thread pool, the size torch.set_num_threads sets)
LDFLAGS = ("-fopenmp",)
# where builds go (a folder per digest); default ~/.cache/starnetd/native
BUILD_DIR_ENV = "STARNETD_NATIVE_DIR"
# the choices of EngineConfig.decoder_kernels
CHOICES = ("auto", "native", "aten")


class NativeUnavailable(RuntimeError):
    """The native kernels cannot be built or loaded here (no compiler, a failed build)."""


def cpu_flags() -> str:
    """The flags line of /proc/cpuinfo ("" where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.strip() for line in f if line.startswith("flags")), "")
    except OSError:
        return ""


def build_digest(flags: str | None = None) -> str:
    """12 hex digits of what a build depends on: the CPU's flags (this CPU's by default), the
    compiler flags, torch's and Python's versions and the source."""
    flags = cpu_flags() if flags is None else flags
    abi = f"{sys.version} {sysconfig.get_config_var('EXT_SUFFIX')}"
    compiler = " ".join(CFLAGS + LDFLAGS)
    text = "\n".join([flags, compiler, torch.__version__, abi, SOURCE.read_text()])
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def build_root() -> Path:
    return Path(os.environ.get(BUILD_DIR_ENV) or Path.home() / ".cache" / "starnetd" / "native")


# written beside a finished build: a process that finds it imports the build directly (a few
# ms), where cpp_extension.load takes 3 s to import itself and check the build
DONE_MARK = "built"
# cpp_extension's lock file in a build folder, and the age past which it is taken as left by a
# build that was killed (a build takes about a minute): without this every later start would
# wait on it forever
LOCK_FILE, STALE_LOCK_S = "lock", 600.0
_BUILD_LOCK = threading.Lock()  # one build per process, whichever thread asks first


def _import(name: str, library: Path) -> ModuleType:
    loader = importlib.machinery.ExtensionFileLoader(name, str(library))
    spec = importlib.util.spec_from_loader(name, loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def _compile(name: str, folder: Path) -> ModuleType:
    from torch.utils import cpp_extension

    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_FILE
    if lock.exists() and time.time() - lock.stat().st_mtime > STALE_LOCK_S:
        log.warning("removing %s, left by a build that did not finish", lock)
        lock.unlink(missing_ok=True)
    module = cpp_extension.load(
        name=name,
        sources=[str(SOURCE)],
        extra_cflags=list(CFLAGS),
        extra_ldflags=list(LDFLAGS),
        build_directory=str(folder),
        verbose=False,
    )
    (folder / DONE_MARK).write_text(f"{module.__file__}\n")
    return module


def _check_runtime(module: ModuleType) -> None:
    """The kernels' OpenMP runtime must be torch's: a second one (a torch built with another
    OpenMP, a renamed libgomp) would size its threads apart from torch.set_num_threads and
    spin a second pool beside torch's. Torch's sets the thread count both see."""
    before = torch.get_num_threads()
    try:
        for threads in {1, before}:
            torch.set_num_threads(threads)
            if module.openmp_threads() != threads:
                raise NativeUnavailable(
                    f"the kernels' OpenMP runtime is not torch's (torch.set_num_threads"
                    f"({threads}), the kernels see {module.openmp_threads()})"
                )
    finally:
        torch.set_num_threads(before)


@functools.lru_cache(maxsize=1)
def _build() -> ModuleType | NativeUnavailable:
    start = time.monotonic()
    with _BUILD_LOCK:
        try:
            name = f"starnetd_kernels_{build_digest()}"
            folder = build_root() / name
            module = None
            if (folder / DONE_MARK).exists():
                try:
                    module = _import(name, folder / f"{name}.so")
                except ImportError as exc:  # a build removed or broken since: make it again
                    log.warning("native decoder kernels %s: %s; rebuilding", name, exc)
                    (folder / DONE_MARK).unlink(missing_ok=True)
            if module is None:
                module = _compile(name, folder)
            _check_runtime(module)
        except Exception as exc:  # no compiler or ninja, a failed build, no home: all say why
            log.warning("native decoder kernels unavailable (%s): the ATen path runs", exc)
            return NativeUnavailable(f"{type(exc).__name__}: {exc}")
    log.info("native decoder kernels %s loaded in %.2f s", name, time.monotonic() - start)
    return module


def load() -> ModuleType:
    """The kernels module, built once per process (and per CPU kind on disk)."""
    built = _build()
    if isinstance(built, NativeUnavailable):
        raise built
    return built


def resolve(setting: str) -> ModuleType | None:
    """EngineConfig.decoder_kernels -> the module to run, or None for the ATen path:
    "aten" never builds; "native" raises NativeUnavailable if it cannot; "auto" falls back."""
    if setting not in CHOICES:
        raise ValueError(f"decoder_kernels must be one of {CHOICES}, got {setting!r}")
    if setting == "aten":
        return None
    try:
        return load()
    except NativeUnavailable:
        if setting == "native":
            raise
        return None


def describe(setting: str) -> dict:
    """What EngineConfig.decoder_kernels runs here, for status and bench: the setting, the
    path ("native" or "aten") and the build's name, or why there is none; for a native build,
    whose bfloat16 step GEMM it runs (kernels.cpp's bf16_gemm: "mkl" or "aten") and its cells'
    activation loops ("avx2" or "generic": use_activation)."""
    built = _build() if setting != "aten" else None
    if isinstance(built, ModuleType):
        return {
            "setting": setting,
            "running": "native",
            "build": built.__name__,
            "bfloat16_gemm": built.bfloat16_gemm(),
            "activation": built.activation(),
        }
    reason = "decoder_kernels = 'aten'" if built is None else str(built)
    return {"setting": setting, "running": "aten", "unavailable": reason}
