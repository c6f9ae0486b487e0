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
workers: a first build takes a minute. Processes that start together build once: the others
wait on the build's lock (build_lock.py), which a builder that is killed cannot leave held.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import logging
import os
import shutil
import sys
import sysconfig
import tempfile
import threading
import time
from pathlib import Path
from types import ModuleType

import torch

from starnetd.model.native import build_lock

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


# written into a finished build's folder (before it is renamed into place): a process that
# finds it imports the build directly (a few ms), where cpp_extension.load takes 3 s to import
# itself and check the build
DONE_MARK = "built"
# One build of a name at a time, across processes: build_lock.held on ``<name>.lock`` beside
# the build folders, which a killed builder cannot leave held. A live holder is waited on for
# up to LOCK_TIMEOUT_S (a build takes about a minute; ten times that is a build that hangs),
# then load() raises NativeUnavailable naming the lock and the holder's pid: the daemon's
# start-up then runs the ATen path ("auto") or exits with EXIT_CONFIG ("native"), not hangs.
LOCK_SUFFIX, LOCK_TIMEOUT_S = ".lock", 600.0
# A build runs in a folder of its own, ``<name>.<random>.partial``, renamed to ``<name>`` once
# it is done: a builder killed mid-build leaves its compiler running on as an orphan, writing
# into that folder, which the next builder never builds in (it clears it, where it can).
PARTIAL_SUFFIX = ".partial"
_BUILD_LOCK = threading.Lock()  # one build per process, whichever thread asks first


def _import(name: str, library: Path) -> ModuleType:
    loader = importlib.machinery.ExtensionFileLoader(name, str(library))
    spec = importlib.util.spec_from_loader(name, loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def _import_built(name: str, folder: Path) -> ModuleType | ImportError | None:
    """The finished build in ``folder``; None where there is none; the ImportError of one that
    is marked built but cannot be imported (its library removed or broken since)."""
    if not (folder / DONE_MARK).exists():
        return None
    try:
        return _import(name, folder / f"{name}.so")
    except ImportError as exc:
        return exc


def _compile(name: str, root: Path) -> ModuleType:
    """Build ``root/name`` under the build lock, unless another process built it meanwhile."""
    from torch.utils import cpp_extension

    folder = root / name
    with build_lock.held(root / f"{name}{LOCK_SUFFIX}", LOCK_TIMEOUT_S):
        built = _import_built(name, folder)
        if isinstance(built, ModuleType):  # built by the process this one waited for
            return built
        if built is not None:
            log.warning("native decoder kernels %s: %s; rebuilding", name, built)
        # the lock is this process's: any partial build is a dead builder's
        for left in root.glob(f"{name}.*{PARTIAL_SUFFIX}*"):
            log.warning("removing %s, left by a build that did not finish", left)
            shutil.rmtree(left, ignore_errors=True)  # its orphaned compiler may still write
        partial = Path(tempfile.mkdtemp(prefix=f"{name}.", suffix=PARTIAL_SUFFIX, dir=root))
        partial.chmod(0o755)  # mkdtemp's 0700 would keep the build from the folder's readers
        try:
            module = cpp_extension.load(
                name=name,
                sources=[str(SOURCE)],
                extra_cflags=list(CFLAGS),
                extra_ldflags=list(LDFLAGS),
                build_directory=str(partial),
                verbose=False,
            )
            (partial / DONE_MARK).write_text(f"{folder / f'{name}.so'}\n")
            if folder.exists():  # a build that is broken, or unfinished by an older starnetd
                old = partial.with_name(f"{partial.name}.old")
                folder.rename(old)
                shutil.rmtree(old, ignore_errors=True)
            partial.rename(folder)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
    # loaded from the partial folder's path: the same file, now under the build's own name
    module.__file__ = str(folder / f"{name}.so")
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
            root = build_root()
            built = _import_built(name, root / name)  # without the lock: a finished build
            module = built if isinstance(built, ModuleType) else _compile(name, root)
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
