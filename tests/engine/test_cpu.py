"""Which dtype the decoder's step GEMM runs in, per CPU kind, and the engine honouring it; the
heap that keeps a tick's freed buffers."""

import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch

from starnetd.config import EngineConfig
from starnetd.engine.cpu import bf16_is_fast, cpu_info, resolve_gemm_dtype
from starnetd.engine.streaming import SceneEngine
from starnetd.tools.sim import WalkerScene

AVX2 = {"capability": "AVX2", "amx": False, "avx512_bf16": False}
AMX = {"capability": "AVX512", "amx": True, "avx512_bf16": True}


def test_auto_is_bfloat16_only_where_the_cpu_has_the_instructions():
    assert resolve_gemm_dtype("auto", AVX2) == torch.float32
    assert resolve_gemm_dtype("auto", AMX) == torch.bfloat16
    assert resolve_gemm_dtype("auto", {**AVX2, "avx512_bf16": True}) == torch.bfloat16
    for info in (AVX2, AMX):  # forced, whatever the CPU
        assert resolve_gemm_dtype("float32", info) == torch.float32
        assert resolve_gemm_dtype("bfloat16", info) == torch.bfloat16
    with pytest.raises(ValueError, match="decoder_gemm must be"):
        resolve_gemm_dtype("float16", AVX2)
    here = cpu_info()  # this machine, as status and bench report it
    assert here["capability"] == torch.backends.cpu.get_cpu_capability()
    assert resolve_gemm_dtype("auto") == (torch.bfloat16 if bf16_is_fast(here) else torch.float32)


def test_the_engine_runs_the_step_gemm_in_the_configured_dtype(zara1_model):
    def predictions(gemm: str, fused: bool = True):
        engine = SceneEngine(zara1_model, EngineConfig(decoder_gemm=gemm), fused=fused)
        scene, out = WalkerScene(30, seed=3), None
        for k in range(10):
            result = engine.push(*scene.frame(k))
            out = result.predictions[-1].samples if result.predictions else out
        return engine.step_dtype, out

    dtype32, exact = predictions("float32")
    dtype16, low = predictions("bfloat16")
    assert (dtype32, dtype16) == (torch.float32, torch.bfloat16)
    error = np.linalg.norm(low - exact, axis=-1)
    assert 0 < error.max() < 0.1 and error.mean() < 0.01
    assert predictions("float32", fused=False)[0] == torch.float32
    with pytest.raises(ValueError, match="an option of the fused decoder"):
        predictions("bfloat16", fused=False)


# Rounds of a hundred 1 MiB arrays, written and freed, as a tick's buffers are. 100 MiB is past
# any trim threshold glibc's own adjustment reaches (at most twice its 32 MiB mmap maximum), so
# with glibc's defaults each round's memory goes back to the kernel whatever was freed before.
# Prints the minor page faults of each round after the first.
_HEAP_ROUNDS = """
import resource, sys
import numpy as np
from starnetd.engine.cpu import keep_freed_heap
print(keep_freed_heap(int(sys.argv[1])))
faults = []
for round_ in range(4):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    buffers = [np.ones(1 << 17) for _ in range(100)]
    del buffers
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(*faults[1:])
"""


def _heap_rounds(keep_mb: int) -> tuple[str, list[int]]:
    # glibc's malloc as it comes: no tunables or another allocator from the environment
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "LD_PRELOAD")
    }
    out = subprocess.run(
        [sys.executable, "-c", _HEAP_ROUNDS, str(keep_mb)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
        env=env,
    ).stdout.splitlines()
    return out[0], [int(f) for f in out[1].split()]


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt's thresholds are glibc's")
def test_kept_freed_heap_serves_the_next_ticks_buffers_without_faulting_pages_in():
    """100 MiB of buffers a round, 25,600 pages. With glibc's defaults each round faults them
    in again; kept (256 MiB), a round after the first reuses them."""
    state, faults = _heap_rounds(0)
    assert state == "glibc's defaults (heap_keep_mb = 0)"
    assert min(faults) > 10_000, faults
    state, faults = _heap_rounds(256)
    assert state == "keeps 256 MiB freed; mmap above 32 MiB", state
    assert max(faults) < 500, faults
