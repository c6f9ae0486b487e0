"""The CPU we run on, and what it makes fast: which dtype the decoder's step GEMM uses, and
how many threads a tick gets.

On a CPU with AMX or AVX-512 BF16 the decoder's [rows, 64] x [64, 256] step GEMM runs about
3.5x faster in bfloat16 than in float32 (measured on such a machine, 2 threads, 2000 rows: MKL's
bfloat16 GEMM with a float32 product, as the native rollout runs it, 65 µs against 229; issue
16); elsewhere bfloat16 is emulated and slower. ``EngineConfig.decoder_gemm`` "auto" picks
bfloat16 only where the instructions are there.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import threading

import torch

GEMM_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


@functools.lru_cache(maxsize=1)
def cpu_info() -> dict:
    """The CPU model, torch's kernel capability and the flags that change which kernels are
    fast (AMX, AVX-512 BF16), from /proc/cpuinfo where there is one."""
    flags: set[str] = set()
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and model == "unknown CPU":
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return {
        "model": model,
        "capability": torch.backends.cpu.get_cpu_capability(),
        "amx": any(f.startswith("amx") for f in flags),
        "avx512_bf16": "avx512_bf16" in flags,
        "cores": os.cpu_count(),
    }


def cpu_description(info: dict | None = None) -> str:
    """One line of what decides a CPU's speed here: "<model>, <torch capability>[ + AMX,
    AVX-512 BF16]" (a training budget in CPU time buys more epochs where GEMMs are faster)."""
    info = cpu_info() if info is None else info
    extras = [
        name for key, name in (("amx", "AMX"), ("avx512_bf16", "AVX-512 BF16")) if info.get(key)
    ]
    return f"{info['model']}, {info['capability']}" + (f" + {', '.join(extras)}" if extras else "")


def bf16_is_fast(info: dict) -> bool:
    return bool(info.get("amx") or info.get("avx512_bf16"))


def resolve_gemm_dtype(name: str, info: dict | None = None) -> torch.dtype:
    """ "auto" -> bfloat16 where the CPU has the instructions for it, else float32."""
    if name == "auto":
        fast = bf16_is_fast(cpu_info() if info is None else info)
        return torch.bfloat16 if fast else torch.float32
    try:
        return GEMM_DTYPES[name]
    except KeyError:
        raise ValueError(f"decoder_gemm must be 'auto' or one of {sorted(GEMM_DTYPES)}") from None


@contextlib.contextmanager
def intra_op_threads(threads: int, after: int | None = None):
    """The body's torch ops and native kernels on ``threads`` intra-op threads, then ``after``
    (default: the count before).

    torch.set_num_threads sets the calling thread's OpenMP and MKL counts (its own: a daemon
    worker changes only its own ticks'), and also torch's process default, which a thread
    reads once, at its first parallel op: a worker sets its own count when it starts."""
    before = torch.get_num_threads()
    restore = before if after is None else after
    if threads == before == restore:
        yield
        return
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(restore)


@functools.lru_cache(maxsize=1)
def sched_idle_reversible() -> bool:
    """Whether a thread of this process may go to SCHED_IDLE and come back to SCHED_OTHER.
    The way back needs RLIMIT_NICE >= 20 or CAP_SYS_NICE (sched(7)): a thread without it
    would stay at SCHED_IDLE for good, starved on a busy host. Tried on a thread of its own."""
    if not hasattr(os, "SCHED_IDLE"):
        return False
    came_back = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # 0: this thread
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            came_back.append(True)
        except OSError:
            pass

    thread = threading.Thread(target=attempt, name="starnetd-sched-probe")
    thread.start()
    thread.join()
    return bool(came_back)


# mallopt(3)'s parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
# glibc's largest mmap threshold on a 64-bit build (DEFAULT_MMAP_THRESHOLD_MAX: 4 MiB x 8)
MMAP_THRESHOLD_MAX = 32 << 20
# what keep_freed_heap last did in this process (status: heap_keep)
_heap_state = "glibc's defaults (not set by this process)"


def keep_freed_heap(keep_mb: int) -> str:
    """Have glibc's malloc keep up to ``keep_mb`` MiB of freed memory mapped, and serve every
    allocation under 32 MiB from its heap: -> what now holds, for status.

    Why: a tick's buffers (at::empty in the rollout, numpy's arrays: megabytes at 100 tracks)
    are freed at its end; by default glibc then returns the heap's free top to the kernel
    (M_TRIM_THRESHOLD) and maps buffers over its threshold afresh (M_MMAP_THRESHOLD), so the
    next tick faults every page in again, zeroed. Measured (models/best.pt, 100 tracks, one
    tick every 0.4 s, in one process): 1,085 minor faults a tick with the defaults, 0 with these
    settings. Setting either turns off glibc's own adjustment of both (mallopt(3)), so both are
    set. The process keeps its peak heap mapped: memory for latency, as a daemon wants. 0 sets
    nothing. (Under a preloaded allocator, jemalloc's or tcmalloc's, this sets glibc's unused
    one: the state then claims what that allocator does not do.)"""
    global _heap_state
    if keep_mb <= 0:
        _heap_state = "glibc's defaults (heap_keep_mb = 0)"
        return _heap_state
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        _heap_state = "not set: no mallopt in this C library"
        return _heap_state
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    keep = min(keep_mb, 2047) << 20  # an int, as mallopt takes it
    if not mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX):
        _heap_state = "not set: mallopt refused M_MMAP_THRESHOLD"
        return _heap_state
    if not mallopt(_M_TRIM_THRESHOLD, keep):
        _heap_state = "partly set: mmap above 32 MiB; mallopt refused M_TRIM_THRESHOLD"
        return _heap_state
    _heap_state = f"keeps {keep >> 20} MiB freed; mmap above {MMAP_THRESHOLD_MAX >> 20} MiB"
    return _heap_state


def heap_state() -> str:
    return _heap_state
