"""Which dtype the decoder's step GEMM runs in, per CPU kind, and the engine honouring it."""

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
