"""The benchmark's arithmetic and pieces (its figures are printed by `starnetd bench`)."""

import pytest
import torch

from starnetd.config import ModelConfig
from starnetd.model.starnet import StarNet
from starnetd.tools import bench
from starnetd.tools.social_gan import (
    PoolHiddenNet,
    SocialGanConfig,
    SocialGanGenerator,
    social_gan_flops,
)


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


def test_the_pairwise_baseline_pools_in_parts_as_in_one(monkeypatch):
    """Its samples pooled a few at a time (memory) give what one part of all of them gives."""
    torch.manual_seed(0)
    pool = bench.PairwisePooling().eval()
    pos, h = torch.randn(7, 12, 2), torch.randn(7, 12, 64)
    with torch.inference_mode():
        whole = pool(pos, h)
        monkeypatch.setattr(bench, "PAIRWISE_PART_ELEMENTS", 2 * 12 * 12 * 512)  # 2 a part
        parts = pool(pos, h)
    assert whole.shape == (7, 12, 8)
    torch.testing.assert_close(parts, whole, atol=1e-6, rtol=0)


def test_engine_and_pairwise_tick_run_and_scale(tmp_path):
    torch.manual_seed(0)
    model = StarNet().eval()
    assert bench.engine_tick_ms(model, 5, samples=4, warm=3, measured=3) > 0
    for interleaved in (False, True):
        ticks = bench.engine_ticks_ms(
            model, [2, 5], samples=2, warm=3, measured=2, interleaved=interleaved
        )
        assert set(ticks) == {2, 5} and min(ticks.values()) > 0
    median, spread = bench.engine_ticks_rounds(model, [2, 5], 3, samples=2, warm=2, measured=2)
    assert set(median) == set(spread) == {2, 5}
    assert all(0 < spread[n][0] <= median[n] <= spread[n][1] for n in (2, 5))
    assert bench.social_gan_ms(5, samples=2, calls=1) > 0
    assert bench.pairwise_tick_ms(5, samples=2, pred_len=2, steps=1) > 0
    assert bench.floor_ms(model.cfg, 5, 4, 12, 8) > 0
    assert bench.kernel_bound_ms(model.cfg, 5, 4, 12) > 0
    early, late = bench.flat_over_time(model, 3, 20, samples=2, measured=2)
    assert early > 0 and late > 0
    precision = bench.int8_step_gemm_us(model.cfg, rows=50)
    assert precision["float32_us"] > 0 and precision["int8_dynamic_us"] > 0
    mem = bench.memory_per_track_bytes(model, n=50)
    assert mem["state_bytes"] == 2 * 8 * 64 * 4  # h and c, obs_len rows of 64 floats


def _table_figures() -> dict:
    return {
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
        "tick_interleaved_ms": {1: 2.5, 10: 5.0},
        "tick_spread_ms": {10: [3.5, 4.5]},
        "shipped_model": "models/best.pt",
        "tick_shipped_ms": {10: 6.25},
        "tick_aten_ms": {10: 5.5},
        "decoder_kernels": {"setting": "auto", "running": "native", "build": "starnetd_x"},
        "social_gan_once_ms": {10: 6.0},
        "social_gan_ms": {10: 12.0},  # the loop form (its key before the once form came)
        "model": bench.BENCH_MODEL,
        "cpu": {"model": "Test CPU", "capability": "AVX2", "cores": 2},
        "flat": {"long_tick": 100, 10: {"tick_10_ms": 4.0, "tick_100_ms": 4.1}},
        "memory_per_track": {"total_bytes": 4096, "state_bytes": 4096, "python_bytes": 0},
        "codec_us": {"detections_100": {"bytes": 10, "encode_us": 1, "decode_us": 1}},
    }


def test_table_renders_every_measured_size():
    r = _table_figures()
    table = bench.format_table(r)
    assert (
        "| 10 | 0.200 | 0.100 | 2.00 | 1.50 | 4.00 | 2.00 | 5.00 | 3.50 – 4.50 | 6.25 | 5.50 |"
        in table
    )
    assert "| 1 | 0.100 | 0.050 | 1.00 |  | 2.00 | 2.00 | 2.50 |  |  |  |" in table
    assert "decoder kernels native (starnetd_x, built for this CPU)" in table
    assert (
        bench.kernels_line({"running": "native", "build": "starnetd_y", "activation": "avx2"})
        == "native (starnetd_y, built for this CPU, cell activation avx2)"
    )
    assert "| tick ms, models/best.pt |" in table
    # every table names the CPU and the model it timed
    assert "CPU: Test CPU, 2 cores, torch capability AVX2" in table
    assert "model: random-init StarNet, default ModelConfig (timing only)" in table
    assert "| model | N = 10 |" in table
    assert "| StarNet tick (this table's `tick ms`) | 4.00 |" in table
    assert f"| {bench.SOCIAL_GAN_LABEL} | 6.0 (1.5×) |" in table
    assert f"| {bench.SOCIAL_GAN_LOOP_LABEL} | 12.0 (3.0×) |" in table
    assert f"| {bench.PAIRWISE_LABEL} | 80.0 (20.0×) |" in table
    assert (
        f"- {bench.SOCIAL_GAN_LOOP_LABEL} / tick, for information (not a target): N = 10: 3.0 ×"
        in table
    )
    # bench --baselines: the same rows and lines under the CPU that ran them
    alone = bench.format_baseline_figures({**r, "threads": 2, "rounds": 3})
    assert alone.startswith("CPU: Test CPU, 2 cores, torch capability AVX2")
    assert f"| {bench.SOCIAL_GAN_LABEL} | 6.0 (1.5×) |" in alone and "N = 10: 3.0 ×" in alone
    assert f"- {bench.SOCIAL_GAN_LABEL} / tick, for information (not a target): N = 10: 1.5 ×" in (
        table
    )
    assert "| 10 | 4.00 | 4.10 |" in table
    assert (
        "- N = 10, tick ≤ 2 ms: 4.00 ms: not met (GEMM+σ alone is 1.50 ms, the floor 2.00 ms)"
        in table
    )
    assert "capacity" not in table  # no Zenoh figures, no Zenoh lines
    r.update(
        e2e_ms={"1 scene x 10 tracks": {"p50": 9.0, "p99": 30.0, "received": 298, "expected": 299}},
        capacity_tracks=1000,
        capacity_by_split={"1x2": 1000, "2x1": 750},
    )
    table = bench.format_table(r)
    assert "| 1 scene x 10 tracks | 298 / 299 | 9.0 / 30.0 |" in table
    assert (
        "capacity at 2.5 Hz: 1000 tracks (scenes of 100; 1 worker(s) x 2 thread(s): 1000, "
        "2 worker(s) x 1 thread(s): 750)"
    ) in table
    assert "- capacity ≥ 3,000 tracks at 2.5 Hz: 1000 tracks: not met" in table
    # why it is not met: the GEMM bound where that alone is over the budget, else the daemon's
    # own tick (a scene of 100 every 13.3 ms a worker at 2.5 Hz)
    r["kernel_bound_ms"] = {100: 20.0}
    assert "need the N = 100 GEMM+σ alone under 13.3 ms; it is 20.0 ms" in bench.format_table(r)
    r["kernel_bound_ms"] = {100: 8.0}
    r["e2e_ms"]["1 scene x 100 tracks"] = {
        "p50": 19.0,
        "p99": 25.0,
        "received": 299,
        "expected": 299,
        "stages_ms": {"tick": {"p50": 17.5, "p99": 20.0}},
    }
    table = bench.format_table(r)
    assert "GEMM+σ alone under" not in table
    assert "leave a scene's tick 13.3 ms; the daemon's 100-track tick at 2.5 Hz is 17.5 ms" in table
    del r["kernel_bound_ms"], r["e2e_ms"]["1 scene x 100 tracks"]
    r.update(
        tick_ms={10: 1.9, 100: 3.0, 1000: 30.0},
        floor_ms={10: 2.0, 100: 2.0, 1000: 20.0},
        gflop_per_tick={10: 0.2, 100: 2.0, 1000: 20.0},
        capacity_tracks=3000,
        pairwise_ms={200: 100.0},
        social_gan_once_ms={},
        social_gan_ms={},
    )
    r["tick_ms"][200], r["floor_ms"][200], r["gflop_per_tick"][200] = 4.0, 3.0, 4.0
    table = bench.format_table(r)
    assert "| Social GAN" not in table and "- Social GAN" not in table  # not timed: no row
    assert f"| {bench.PAIRWISE_LABEL} | 100.0 (25.0×) |" in table
    for line in (
        "- ≥ 20 × faster than pairwise at N = 200 (pooling at every decoder step): 25 ×: met",
        "- N = 100, tick ≤ 2 × floor: 1.50 ×: met",
        "- N = 10, tick ≤ 2 ms: 1.90 ms: met",
        "- cost(1000) / cost(100) ≤ 11: 10.00: met",
        "- capacity ≥ 3,000 tracks at 2.5 Hz: 3000 tracks: met",
    ):
        assert line in table, line


def test_social_gan_predicts_k_futures_of_every_person():
    torch.manual_seed(0)
    cfg = SocialGanConfig(pred_len=5)
    model = SocialGanGenerator(cfg).eval()
    obs_traj = torch.cumsum(torch.randn(cfg.obs_len, 6, 2), dim=0)  # [obs_len, N, 2]
    with torch.no_grad():
        pred = model(obs_traj, samples=3)
    assert pred.shape == (3, 5, 6, 2)  # [K, T, N, 2]
    assert torch.isfinite(pred).all()
    # the K samples differ only by their noise: one vector per sample, shared by the scene
    noise = torch.randn(1, cfg.noise_dim)
    with torch.no_grad():
        same = model(obs_traj, samples=2, noise=noise.repeat(2, 1))
    torch.testing.assert_close(same[0], same[1])


def test_social_gan_is_equivariant_to_the_order_of_people():
    torch.manual_seed(1)
    cfg = SocialGanConfig(pred_len=4)
    model = SocialGanGenerator(cfg).eval()
    obs_traj = torch.cumsum(torch.randn(cfg.obs_len, 7, 2), dim=0)
    perm = torch.randperm(7)
    noise = torch.randn(2, cfg.noise_dim)
    with torch.no_grad():
        pred = model(obs_traj, samples=2, noise=noise)
        pred_perm = model(obs_traj[:, perm], samples=2, noise=noise)
    torch.testing.assert_close(pred_perm, pred[:, :, perm])
    # and the pool alone, in every chunking of its pairs (whole scenes, rows of one scene)
    h, pos = torch.randn(3, 7, cfg.encoder_h_dim), torch.randn(3, 7, 2)
    pool = PoolHiddenNet(cfg).eval()
    with torch.no_grad():
        pooled = pool(h, pos)
        for max_pairs in (1, 10, 49, 100):
            pool.max_pairs = max_pairs
            torch.testing.assert_close(pool(h, pos), pooled)
            torch.testing.assert_close(pool(h[:, perm], pos[:, perm]), pooled[:, perm])


def test_social_gan_pools_over_all_pairs_once():
    """Its cost grows with N^2: the pool's MLP sees N^2 pairs a call (K N^2 in the authors'
    evaluation loop, a generator call per sample)."""
    cfg = SocialGanConfig(pred_len=3)
    model = SocialGanGenerator(cfg).eval()
    seen = []
    model.pool_net.mlp_pre_pool[0].register_forward_hook(
        lambda module, args, out: seen.append(args[0].shape[:-1].numel())
    )
    for n in (4, 8, 16):
        for encode_once, pairs in ((True, n * n), (False, 5 * n * n)):
            seen.clear()
            with torch.no_grad():
                model(torch.randn(cfg.obs_len, n, 2), samples=5, encode_once=encode_once)
            assert sum(seen) == pairs
    for encode_once in (True, False):
        flops = [social_gan_flops(cfg, n, 20, encode_once) for n in (100, 200)]
        assert flops[1]["pool"] == 4 * flops[0]["pool"]
        assert flops[1]["rest"] == 2 * flops[0]["rest"]
    # at N = 100 the pool is most of it (48 * 512 + 512 * 8 multiply-adds per pair), where the
    # decoder's 20 samples weigh less; repeated per sample, nearly all
    once, loop = social_gan_flops(cfg, 100, 20), social_gan_flops(cfg, 100, 20, False)
    assert once["pool"] > once["rest"] and loop["pool"] > 20 * loop["rest"]
    assert loop["pool"] == 20 * once["pool"] and loop["rest"] > once["rest"]


def test_social_gan_predicts_the_same_whether_it_encodes_once_or_per_sample():
    """The noise enters after the pool: encoding and pooling once for the K samples is the
    same function as the authors' loop, which repeats them per sample."""
    torch.manual_seed(2)
    cfg = SocialGanConfig(pred_len=6)
    model = SocialGanGenerator(cfg).eval()
    obs_traj = torch.cumsum(torch.randn(cfg.obs_len, 9, 2), dim=0)
    noise = torch.randn(4, cfg.noise_dim)
    with torch.no_grad():
        once = model(obs_traj, samples=4, noise=noise)
        loop = model(obs_traj, samples=4, noise=noise, encode_once=False)
    assert once.shape == (4, 6, 9, 2)
    torch.testing.assert_close(once, loop)
    assert not torch.allclose(once[0], once[1])  # the samples differ: their noise does


def test_issue_16_targets_are_those_of_the_cpu_kind_and_use_the_daemons_own_tick():
    base = {
        "tick_ms": {1: 1.5, 10: 3.0, 100: 14.0, 500: 60.0},
        "floor_ms": {1: 1.0, 10: 2.0, 100: 10.0, 500: 50.0},
        "kernel_bound_ms": {10: 2.5},
        "flat": {"long_tick": 100, 10: {"tick_10_ms": 3.0, "tick_100_ms": 3.1}},
        "e2e_ms": {
            "1 scene x 10 tracks": {
                "p50": 6.5,
                "p99": 12.0,
                "received": 299,
                "stages_ms": {"tick": {"p50": 5.0, "p99": 8.0}},
            },
            "1 scene x 100 tracks": {  # 3 ms above its tick at p50: not met
                "p50": 20.0,
                "p99": 25.0,
                "received": 299,
                "stages_ms": {"tick": {"p50": 17.0, "p99": 22.0}},
            },
        },
        "capacity_tracks": 2000,
    }
    avx2 = bench.latency_target_lines({**base, "cpu": {"amx": False, "avx512_bf16": False}})
    amx = bench.latency_target_lines({**base, "cpu": {"amx": True, "avx512_bf16": True}})
    for lines in (avx2, amx):
        assert any(
            line.startswith("- 1 scene x 10 tracks: end to end")
            and "tick + 1.5 ms, tick + 4.0 ms over 299 ticks: met" in line
            for line in lines
        ), lines
        assert any("1 scene x 100 tracks" in line and line.endswith("not met") for line in lines)
        assert "- N = 10, tick ≤ 1.5 × kernel bound (GEMM+σ): 1.20 ×: met" in lines
        assert "- N = 1, tick ≤ 2 ms: 1.50 ms: met" in lines
        assert "- flat tick over 100 ticks (within 10 %): 1.03 × at worst: met" in lines
    # 1.4 x floor at N = 100: within bf16's 1.5, beyond float32's 1.36
    assert "- N = 100, tick ≤ 1.5 × floor (bf16 CPU kind): 1.40 ×: met" in amx
    assert "- N = 100, tick ≤ 1.36 × floor (float32 CPU kind): 1.40 ×: not met" in avx2
    assert (
        "- capacity ≥ 3,000 tracks at 2.5 Hz on 2 cores (bf16 CPU kind): 2000 tracks: not met"
        in amx
    )
    assert not any("capacity" in line for line in avx2)
    # within both bounds, but over 29 ticks (--quick): the target is over 100 or more
    quick = {**base["e2e_ms"]["1 scene x 10 tracks"], "received": 29}
    lines = bench.latency_target_lines({**base, "e2e_ms": {"1 scene x 10 tracks": quick}})
    assert any("over 29 ticks: not met" in line for line in lines), lines


def test_a_ratio_is_of_figures_measured_together(monkeypatch):
    """Each round's floor and GEMM+σ are timed beside its ticks, and the ratios that decide the
    targets are the rounds' own: here the machine is twice as slow in the second round (all of
    its figures); the rounds' ratios are 1.2, 1.2 and 1.8 (median 1.2), the medians' 1.8."""
    slow = iter([1.0, 2.0, 1.0])  # the rounds' speed
    speed = {"now": 1.0}

    def floor(cfg, n, *args):
        speed["now"] = next(slow)
        return 10.0 * speed["now"]

    monkeypatch.setattr(bench, "floor_ms", floor)
    monkeypatch.setattr(bench, "kernel_bound_ms", lambda cfg, n, *a: 5.0 * speed["now"])
    ticks = iter([12.0, 24.0, 18.0])
    monkeypatch.setattr(bench, "engine_ticks_ms", lambda model, sizes, *a, **k: {100: next(ticks)})
    r = bench.ticks_beside_bounds(StarNet().eval(), [100], 3)
    assert r["tick_ms"] == {100: 18.0} and r["floor_ms"] == {100: 10.0}
    assert r["tick_spread_ms"] == {100: [12.0, 24.0]}
    assert r["tick_per_floor"] == {100: 1.2} and r["tick_per_bound"] == {100: 2.4}
    # the targets read the rounds' ratios where the run kept them, else the medians'
    kept = {**r, "tick_per_floor": {100: 1.3}, "cpu": {"amx": False, "avx512_bf16": False}}
    assert "- N = 100, tick ≤ 1.36 × floor (float32 CPU kind): 1.30 ×: met" in (
        bench.latency_target_lines(kept)
    )
    assert bench.tick_ratio({"tick_ms": {10: 3.0}, "floor_ms": {10: 2.0}}, "floor", 10) == 1.5
    # the table's column and issue 6's lines read them too
    table = bench.format_table({**_table_figures(), "tick_per_floor": {1: 1.25, 10: 1.75}})
    assert "| 10 | 0.200 | 0.100 | 2.00 | 1.50 | 4.00 | 1.75 |" in table
    kept_6 = {"tick_ms": {100: 30.0}, "floor_ms": {100: 10.0}, "tick_per_floor": {100: 1.9}}
    assert "- N = 100, tick ≤ 2 × floor: 1.90 ×: met" in bench.target_lines(kept_6)


def test_checkpoints_are_timed_side_by_side_with_their_own_samples(tmp_path):
    """`starnetd bench --checkpoint A --checkpoint B`: both run, each with its own K, and the
    table states the issue-12 verdict at N = 100 (the figures are the bench's, not checked)."""
    from starnetd.config import ModelConfig
    from starnetd.model.checkpoint import save_model
    from starnetd.model.starnet import StarNet
    from starnetd.tools.bench import checkpoint_figures, format_checkpoints

    new = tmp_path / "hypotheses.pt"
    model = StarNet(ModelConfig(host_frame="agent", agent_feature="bump", hypotheses=6))
    save_model(new, model, dt_s=0.4, obs_len=8, pred_len=12, min_obs=2)
    old = "models/starnet-zara1.pt"
    r = checkpoint_figures([old, str(new)], sizes=(5, 100), warm=2, measured=2, threads=1)
    assert r["checkpoints"] == [old, str(new)] and r["ratio"][0] == {5: 1.0, 100: 1.0}
    assert all(t > 0 for t in r["tick_ms"][1].values())
    table = format_checkpoints(r)
    assert f"N = 100: `{new}` costs" in table and "issue 12's 1.25 ×" in table


@pytest.mark.slow
def test_settings_take_turns_each_on_a_daemon_of_its_own():
    """`starnetd bench --setting A --setting B`: a daemon per setting and run, in turn, each
    with its setting applied (seen in its own status); the figures are the bench's."""
    from starnetd.tools.bench_zenoh import format_settings_e2e, settings_e2e

    settings = ("helpers_sched_idle = false", "heap_keep_mb = 0", "")
    rows = settings_e2e(settings, threads=2, tracks=3, runs=1, ticks=4)
    assert [r["setting"] for r in rows] == [*settings[:2], "(defaults)"]
    assert all(r["received"] > 0 and r["p50"] > 0 and r["faults_per_tick"] >= 0 for r in rows)
    assert [r["status"]["torch_threads"] for r in rows] == [2, 2, 2]
    off = "off: helpers_sched_idle = false"
    assert [r["status"]["helpers_sched_idle"] == off for r in rows] == [True, False, False]
    heaps = [r["status"]["heap_keep"] for r in rows]
    defaults = "glibc's defaults (heap_keep_mb = 0)"
    assert heaps[1] == defaults and heaps[0] == heaps[2] != defaults, heaps
    table = format_settings_e2e(rows)
    assert "| 1 | `helpers_sched_idle = false` |" in table and "| 1 | `(defaults)` |" in table


@pytest.mark.slow
def test_fleet_bench_measures_a_router_restart():
    """`starnetd bench --fleet`'s router-restart part, once, small: every scene is predicted
    again after the router is back (the figures are the bench's, not checked)."""
    from starnetd.tools.bench_fleet import format_fleet, router_restart_gaps

    restart = router_restart_gaps(restarts=1, scenes=3, tracks=5)
    assert restart["restarts"] == 1 and restart["max_ms"] > 0
    failover = {"kills": 0, "scenes": 0, "tracks_per_scene": 0, "affected": 0}
    failover.update(p50_ms=0.0, p99_ms=0.0, max_ms=0.0)
    text = format_fleet(
        {"capacity_tracks": {"1 x 2": 1}, "failover": failover, "router_restart": restart}
    )
    assert "Router restart: the router killed (SIGKILL) and restarted 1 times" in text


def test_a_write_rewrites_its_cpu_kinds_section_and_keeps_the_other_kinds_and_the_soak():
    float32_run = _table_figures()
    bf16_run = {**float32_run, "cpu": {**float32_run["cpu"], "amx": True}, "torch": "bf16-run"}
    soak = "## Soak (issue 11)\n\nwritten by hand\n"
    first = bench.benchmarks_markdown("# Benchmarks\n\nold intro\n\n" + soak, float32_run, "c1", 2)
    assert first.count(bench.KIND_HEADING) == 1 and first.endswith(soak)
    both = bench.benchmarks_markdown(first, bf16_run, "c2", 2)
    sections = [line for line in both.splitlines() if line.startswith("## ")]
    assert sections == [
        bench.KIND_HEADING + bench.CPU_KINDS["bf16"],
        bench.KIND_HEADING + bench.CPU_KINDS["float32"],
        "## Soak (issue 11)",
    ]
    float32_section = first[first.index(bench.KIND_HEADING) : first.index("## Soak")]
    assert float32_section in both  # the other kind's section, as it was
    assert "Generated by `c2`" in both and "bf16-run" in both and "old intro" not in both
    again = bench.benchmarks_markdown(both, {**float32_run, "torch": "rerun"}, "c3", 2)
    assert "Generated by `c1`" not in again and "Generated by `c3`" in again
    assert "Generated by `c2`" in again and again.endswith(soak)


@pytest.mark.slow
def test_the_neighbours_bench_sends_its_scenes_to_one_worker_or_pins_them_apart():
    """`starnetd bench --neighbours`, small: the neighbour's frames are sent at its rate and
    predicted, the small scene's beside them, on one daemon per case, the two-worker case
    with the neighbour pinned apart (the figures are the bench's, not checked)."""
    from starnetd.tools.bench_neighbours import Heavy, format_neighbours, neighbour_figures

    cases = [Heavy(20, 2.5, workers=2), Heavy(20, 20.0)]
    r = neighbour_figures(threads=1, ticks=5, cases=cases)
    real_time, fast = r["cases"]
    assert [c["case"] for c in r["cases"]] == [
        "beside 20 tracks at 2.5 Hz, in real time, pinned to the other of 2 workers",
        "beside 20 tracks at 20 Hz, 8 x real time",
    ]
    assert [c["workers"] for c in r["cases"]] == [2, 1]
    # the pin put the neighbour on worker 0, the small scene on the other
    assert [w["scenes"] for w in real_time["worker_status"]] == [1, 1]
    assert all(c["small"]["received"] > 0 and c["heavy_ticks"] > 0 for c in r["cases"])
    # the same seconds of sending: 8 x the frames (their stamps run ahead: few are ticks)
    assert fast["heavy_sent"] > 4 * real_time["heavy_sent"] > 0
    table = format_neighbours(r)
    assert "| beside 20 tracks at 20 Hz, 8 x real time | " in table


def test_the_ros2_bench_times_both_topics_and_names_the_cpu():
    from starnetd.tools.bench_ros2 import format_ros2, ros2_figures

    r = ros2_figures(repeats=1, sizes=(3,), drawn=(2,))
    (row,) = r["rows"]
    assert row["tracks"] == 3 and row["markers"]["bytes"] > row["planner"]["bytes"] > 0
    assert row["markers"]["ms"] > 0 and row["planner"]["ms"] > 0
    table = format_ros2(r)
    assert "CPU:" in table and "| 3 | 2 |" in table


def test_a_part_written_to_a_file_without_its_block_is_refused_before_it_measures(tmp_path):
    """`bench --tiers --write BENCHMARKS.md` (the command README quoted) wrote README.md's tiers
    block, whatever file it named; a file without the block was left alone silently. Now the
    file named is written, and one without the block is a usage error before any measuring
    (a --fleet part takes minutes)."""
    from click.testing import CliRunner

    from starnetd.cli import main

    target = tmp_path / "BENCHMARKS.md"
    for text in ("# no blocks here\n", "<!-- BEGIN tiers -->\nan END marker missing\n"):
        target.write_text(text)
        r = CliRunner().invoke(main, ["bench", "--tiers", "--write", str(target)])
        assert r.exit_code == 2, r.output
        assert "has no <!-- BEGIN tiers --> block" in r.output and "README.md" in r.output
        assert target.read_text() == text
    readme = tmp_path / "README.md"
    readme.write_text("before\n<!-- BEGIN tiers -->\nold\n<!-- END tiers -->\nafter\n")
    r = CliRunner().invoke(main, ["bench", "--tiers", "--write", str(readme)])
    assert r.exit_code == 0, r.output
    text = readme.read_text()
    assert text.startswith("before\n<!-- BEGIN tiers -->\nMeasured by `starnetd bench --tiers")
    assert "| compact |" in text and "old" not in text and text.endswith("after\n")
