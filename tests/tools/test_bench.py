"""The benchmark's arithmetic and pieces (its figures are printed by `starnetd bench`)."""

import torch

from starnetd.config import ModelConfig
from starnetd.model.starnet import StarNet
from starnetd.tools import bench


def test_tick_flops_counts_the_gate_matmuls():
    cfg = ModelConfig()
    n, k, t, obs = 100, 20, 12, 8
    # decoder: K*N rows x t steps, input [q, dp, z] (74) + hidden (64) -> 4*64 gates
    dec = k * n * t * 4 * 64 * (74 + 64)
    enc = n * obs * 4 * 64 * (66 + 64)
    hub = obs * 4 * 32 * (64 + 32) * (1 + k * (t - 1))
    assert bench.tick_flops(cfg, n, k, t, obs) == 2.0 * (dec + enc + hub)


def test_fused_tick_flops_counts_what_the_folded_decoder_multiplies():
    cfg = ModelConfig()
    n, k, t, obs = 100, 20, 12, 8
    # noise (8) per row, step 1 on [q, dp | h] (130) per agent, then h (64) plus the
    # one-stream term (2) per row
    dec = k * n * 4 * 64 * 8 + n * 4 * 64 * 130 + (t - 1) * k * n * 4 * 64 * (64 + 2)
    enc = n * obs * 4 * 64 * (66 + 64)
    hub = obs * 4 * 32 * 96 + k * (t - 1) * (4 * 32 * 96 + 8 * 64 * 32)
    assert bench.fused_tick_flops(cfg, n, k, t, obs) == 2.0 * (dec + enc + hub)
    assert bench.fused_tick_flops(cfg, n, k, t, obs) < 0.55 * bench.tick_flops(cfg, n, k, t, obs)


def test_engine_and_pairwise_tick_run_and_scale(tmp_path):
    torch.manual_seed(0)
    model = StarNet().eval()
    assert bench.engine_tick_ms(model, 5, samples=4, warm=3, measured=3) > 0
    assert bench.pairwise_tick_ms(5, samples=2, pred_len=2, steps=1) > 0
    assert bench.floor_ms(model.cfg, 5, 4, 12, 8) > 0
    assert bench.kernel_bound_ms(model.cfg, 5, 4, 12) > 0
    early, late = bench.flat_over_time(model, 3, 20, samples=2, measured=2)
    assert early > 0 and late > 0
    precision = bench.int8_step_gemm_us(model.cfg, rows=50)
    assert precision["float32_us"] > 0 and precision["int8_dynamic_us"] > 0
    mem = bench.memory_per_track_bytes(model, n=50)
    assert mem["state_bytes"] == 2 * 8 * 64 * 4  # h and c, obs_len rows of 64 floats


def test_table_renders_every_measured_size():
    r = {
        "threads": 2,
        "samples": 20,
        "pred_len": 12,
        "torch": "x",
        "tick_ms": {1: 2.0, 10: 4.0},
        "floor_ms": {1: 1.0, 10: 2.0},
        "gflop_per_tick": {1: 0.1, 10: 0.2},
        "fused_gflop_per_tick": {1: 0.05, 10: 0.1},
        "kernel_bound_ms": {10: 1.5},
        "pairwise_ms": {10: 80.0},
        "flat": {"long_tick": 100, 10: {"tick_10_ms": 4.0, "tick_100_ms": 4.1}},
        "memory_per_track": {"total_bytes": 4096, "state_bytes": 4096, "python_bytes": 0},
        "codec_us": {"detections_100": {"bytes": 10, "encode_us": 1, "decode_us": 1}},
    }
    table = bench.format_table(r)
    assert "| 10 | 0.200 | 0.100 | 2.00 | 1.50 | 4.00 | 2.00 | 80.0 | 20.0x |" in table
    assert "| 10 | 4.00 | 4.10 |" in table
    assert (
        "- N = 10, tick ≤ 2 ms: 4.00 ms: not met (GEMM+σ alone is 1.50 ms, the floor 2.00 ms)"
        in table
    )
    assert "capacity" not in table  # no Zenoh figures, no Zenoh lines
    r.update(
        e2e_ms={"1 scene x 10 tracks": {"p50": 9.0, "p99": 30.0}},
        capacity_tracks=1000,
        capacity_by_split={"1x2": 1000, "2x1": 750},
    )
    table = bench.format_table(r)
    assert (
        "capacity at 2.5 Hz: 1000 tracks (scenes of 100; 1 worker(s) x 2 thread(s): 1000, "
        "2 worker(s) x 1 thread(s): 750)"
    ) in table
    assert "- capacity ≥ 3,000 tracks at 2.5 Hz: 1000 tracks: not met" in table
    r.update(
        tick_ms={10: 1.9, 100: 3.0, 1000: 30.0},
        floor_ms={10: 2.0, 100: 2.0, 1000: 20.0},
        gflop_per_tick={10: 0.2, 100: 2.0, 1000: 20.0},
        capacity_tracks=3000,
    )
    table = bench.format_table(r)
    for line in (
        "- N = 100, tick ≤ 2 × floor: 1.50 ×: met",
        "- N = 10, tick ≤ 2 ms: 1.90 ms: met",
        "- cost(1000) / cost(100) ≤ 11: 10.00: met",
        "- capacity ≥ 3,000 tracks at 2.5 Hz: 3000 tracks: met",
    ):
        assert line in table, line
