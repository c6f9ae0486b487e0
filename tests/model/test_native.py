"""model/native: the fused decoder's kernels built for this CPU (the rollout itself is held to
the reference by test_fused.py on both paths); here their edges: bad arguments, the fallback."""

import logging
import signal
import subprocess
import sys
import threading
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from starnetd.config import EngineConfig
from starnetd.engine.cpu import sched_idle_reversible
from starnetd.engine.noise import decoder_latent
from starnetd.engine.streaming import SceneEngine
from starnetd.model import native
from starnetd.model.checkpoint import load_model
from starnetd.model.fused import select_rollout
from starnetd.research import data
from starnetd.research.batch import collate
from starnetd.tools.sim import WalkerScene
from starnetd.wire.messages import summarize


@pytest.mark.parametrize("loops", ["this build's", "the other"])
def test_the_cell_activation_matches_torch_over_the_whole_range(request, native_kernels, loops):
    """Either loops (kernels.cpp use_activation: the AVX2 intrinsics and the compiler's)."""
    if loops == "the other":
        native_kernels = request.getfixturevalue("other_activation")
    torch.manual_seed(0)
    rows, hd = 37, 20  # not a multiple of any vector width (8 or 16 lanes): the scalar tails
    gates = torch.randn(rows, 4 * hd) * 30  # saturated gates too: |x| up to ~100
    gates[0, :] = torch.tensor([-200.0, 200.0]).repeat(2 * hd)  # beyond the exp's clamp
    gates[1, :3] = float("nan")  # a NaN stays NaN through the clamps, as in torch
    c0 = torch.randn(rows, hd) * 3
    operand = torch.zeros(rows, 5 + hd)  # h is a strided view, as in the step GEMM's operand
    c = c0.clone()
    native_kernels.lstm_activate(gates, c, operand[:, 5:])
    i, f, o = (gates[:, k * hd : (k + 1) * hd].sigmoid() for k in range(3))
    c_ref = f * c0 + i * gates[:, 3 * hd :].tanh()
    close = dict(atol=1e-6, rtol=1e-6, equal_nan=True)
    torch.testing.assert_close(c, c_ref, **close)
    torch.testing.assert_close(operand[:, 5:], o * c_ref.tanh(), **close)
    assert c[1, :3].isnan().all() and not c[2:].isnan().any()
    assert not operand[:, :5].any()  # the columns beside h untouched
    with pytest.raises(RuntimeError, match="use_activation: 'avx2' or 'generic'"):
        native_kernels.use_activation("sse")


def test_the_native_weight_head_is_the_models(native_kernels):
    """NativeEncoder.hypothesis_weights (one native call) against StarNet.hypothesis_weights,
    h a strided view as the engine's rows are; rows are probabilities."""
    from starnetd.model.fused import native_encoder

    model, _ = load_model(Path(__file__).resolve().parents[2] / "models" / "best.pt")
    torch.manual_seed(0)
    operand = torch.randn(13, 3 + model.cfg.host_hidden) * 2
    h = operand[:, 3:]
    with torch.inference_mode():
        got = native_encoder(model, native_kernels).hypothesis_weights(h)
        ref = model.hypothesis_weights(h)
    assert got.shape == (13, model.cfg.hypotheses)
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
    assert (got >= 0).all() and torch.allclose(got.sum(1), torch.ones(13), atol=1e-6)
    w1_t, b1, w2_t, b2 = native_encoder(model, native_kernels).weight_head
    with pytest.raises(RuntimeError, match="hypothesis_weights: h"):
        native_kernels.hypothesis_weights(h[:, 1:], w1_t, b1, w2_t, b2)  # Hd - 1 columns
    with pytest.raises(RuntimeError, match="hypothesis_weights: h"):  # no hypotheses
        native_kernels.hypothesis_weights(h, w1_t, b1, w2_t[:, :0].contiguous(), b2[:0])


GEMM_SHAPES = [
    (1, 7, 32),  # one row: the single-row tiles
    (21, 98, 256),  # full tiles (4 or 6 rows) and remainder rows; 64- or 16-wide column tiles
    (23, 98, 256),  # the largest remainder of either tile (5 rows of 6, 3 of 4)
    (20, 98, 256),  # 2 rows of 6 left (and none of 4)
    (10, 96, 128),  # the hub's step at ten people's samples a thread: 4 rows left, or 2
    (6, 33, 96),  # 64 + 32 columns of the AVX-512 tile
    (400, 96, 128),  # many tiles in several parallel tasks
    (5, 16, 48),  # a width the tiles do not cover: MKL's call
    (3000, 40, 128),  # a product past the tiles' size: MKL's call (gemm; a given tile runs it)
]


@pytest.mark.parametrize("tile", ["this build's", "avx512", "avx2"])
@pytest.mark.parametrize("rows, inner, cols", GEMM_SHAPES)
def test_the_gemm_is_torchs_addmm(native_kernels, rows, inner, cols, tile):
    """Every tile shape on every CPU: a build runs one (by its -march), the other is checked
    here through gemm_with_tile."""
    if tile == "this build's":
        gemm = native_kernels.gemm
    else:

        def gemm(out, base, a, b):
            native_kernels.gemm_with_tile(out, base, a, b, tile)

    torch.manual_seed(rows)
    wide = torch.randn(rows, inner + 3)
    a = wide[:, 3:]  # a strided operand, as the step GEMM's [u term | h] views are
    b = torch.randn(inner, cols)
    bias, base = torch.randn(cols), torch.randn(rows, cols)
    strided_base = torch.randn(rows, cols + 7)[:, 7:]  # a base with a row stride of its own
    out = torch.empty(rows, cols)
    if tile != "this build's" and cols % 32:
        with pytest.raises(RuntimeError, match="multiple of 32"):
            gemm(out, bias, a, b)
        return
    gemm(out, bias, a, b)
    torch.testing.assert_close(out, torch.addmm(bias, a, b), atol=1e-4, rtol=1e-5)
    gemm(out, base, a, b)
    torch.testing.assert_close(out, torch.addmm(base, a, b), atol=1e-4, rtol=1e-5)
    gemm(out, strided_base, a, b)
    torch.testing.assert_close(out, torch.addmm(strided_base, a, b), atol=1e-4, rtol=1e-5)
    expected = torch.addmm(out, a, b)
    gemm(out, out, a, b)  # in place: base is out
    torch.testing.assert_close(out, expected, atol=1e-4, rtol=1e-5)
    wide_out = torch.zeros(rows, cols + 5)
    gemm(wide_out[:, 5:], base, a, b)  # out with a row stride of its own
    torch.testing.assert_close(wide_out[:, 5:], torch.addmm(base, a, b), atol=1e-4, rtol=1e-5)
    assert not wide_out[:, :5].any()
    with pytest.raises(RuntimeError, match="gemm: a"):
        gemm(out, bias, a, torch.randn(inner + 1, cols))


def test_the_build_runs_the_tile_of_its_cpu(native_kernels):
    """AVX-512's 32 vector registers hold the 4 x 64 tile; AVX2's 16 do not (they spill)."""
    flags = native.cpu_flags().split()
    if "avx512f" in flags:
        expected = "avx512"
    else:
        expected = "avx2" if {"avx2", "fma"} <= set(flags) else "generic"
    assert native_kernels.gemm_tile() == expected
    out, a, b = torch.empty(2, 32), torch.randn(2, 4), torch.randn(4, 32)
    with pytest.raises(RuntimeError, match='tile must be "avx512" or "avx2"'):
        native_kernels.gemm_with_tile(out, torch.zeros(32), a, b, "sse")


def test_bad_arguments_are_refused_with_a_reason(native_kernels):
    rows, width, streams = 8, 4, 2
    p = torch.zeros(rows, 2)
    crowd_max = torch.zeros(1, 1, 3 + width)
    r_msg = torch.zeros(streams, width)
    group = torch.zeros(rows, dtype=torch.long)
    out = torch.empty(rows, width)

    def feature(row_stream, gated=False):
        native_kernels.agent_feature(
            p, torch.zeros(2, width), crowd_max, 3, group, r_msg, row_stream, out, gated, 9.0
        )

    feature(torch.zeros(rows, dtype=torch.long))  # well formed
    with pytest.raises(RuntimeError, match=r"row_stream\[3\] = 2, expected \[0, 2\)"):
        feature(torch.tensor([0, 1, 0, 2, 0, 1, 0, 1]))
    with pytest.raises(RuntimeError, match="row_stream: expected a contiguous int64"):
        feature(torch.zeros(rows, dtype=torch.int32))
    with pytest.raises(RuntimeError, match="gates: expected a float32 CPU tensor"):
        native_kernels.lstm_activate(torch.zeros(2, 8, dtype=torch.float64), p, p)
    with pytest.raises(RuntimeError, match="lstm_activate: gates"):
        native_kernels.lstm_activate(torch.zeros(rows, 12), torch.zeros(rows, 2), p)


def test_a_build_is_keyed_by_the_cpu_it_was_made_for():
    avx2, avx512 = "flags : fpu sse2 avx2 fma", "flags : fpu sse2 avx2 fma avx512f amx_tile"
    assert native.build_digest(avx2) != native.build_digest(avx512)
    assert native.build_digest(avx2) == native.build_digest(avx2)  # a digest, not a random name


def _fake_builds(monkeypatch, tmp_path, error: Exception | None = None) -> list[Path]:
    """cpp_extension.load, replaced by one that writes the library into the folder it is given
    (or raises ``error``) and returns a module on torch's OpenMP runtime; -> its folders."""
    from torch.utils import cpp_extension

    folders: list[Path] = []

    def fake_load(name, build_directory, **_):
        folder = Path(build_directory)
        folders.append(folder)
        assert folder.is_dir() and not any(folder.iterdir()), "a fresh folder for each build"
        if error is not None:
            (folder / "kernels.o").write_text("half an object file")
            raise error
        (folder / f"{name}.so").write_text("the library")
        module = types.ModuleType(name)
        module.__file__ = str(folder / f"{name}.so")
        module.openmp_threads = torch.get_num_threads  # type: ignore[attr-defined]
        return module

    monkeypatch.setenv(native.BUILD_DIR_ENV, str(tmp_path))
    monkeypatch.setattr(cpp_extension, "load", fake_load)
    return folders


def test_a_removed_build_is_made_again_in_a_folder_of_its_own(monkeypatch, tmp_path):
    """A folder marked built whose library is gone (or broken) is rebuilt, not a permanent
    fallback. The build runs in a new folder renamed into place when done, never in one a
    killed builder left (its orphaned compiler may still write there), which is removed."""
    name = f"starnetd_kernels_{native.build_digest()}"
    folder = tmp_path / name
    folder.mkdir()
    (folder / native.DONE_MARK).write_text("gone.so\n")
    (folder / "lock").write_text("")  # cpp_extension's, from a build killed in this folder
    left = tmp_path / f"{name}.x1y2{native.PARTIAL_SUFFIX}"  # a killed builder's
    left.mkdir()
    (left / "kernels.o").write_text("half an object file")
    builds = _fake_builds(monkeypatch, tmp_path)
    built = native._build.__wrapped__()
    assert isinstance(built, types.ModuleType), built
    assert len(builds) == 1 and builds[0].parent == tmp_path
    assert builds[0].name.startswith(f"{name}.") and builds[0].name.endswith(".partial")
    assert sorted(p.name for p in folder.iterdir()) == [native.DONE_MARK, f"{name}.so"]
    assert built.__file__ == str(folder / f"{name}.so")
    assert not list(tmp_path.glob(f"*{native.PARTIAL_SUFFIX}*"))
    assert native._import_built(name, folder) is not None  # marked built: no rebuild next time


def test_a_failed_build_leaves_nothing_marked_built_nor_the_lock_held(monkeypatch, tmp_path):
    builds = _fake_builds(monkeypatch, tmp_path, error=RuntimeError("g++: internal error"))
    failed = native._build.__wrapped__()
    assert isinstance(failed, native.NativeUnavailable) and "g++: internal error" in str(failed)
    name = f"starnetd_kernels_{native.build_digest()}"
    assert len(builds) == 1 and not builds[0].exists() and not (tmp_path / name).exists()
    with native.build_lock.held(tmp_path / f"{name}{native.LOCK_SUFFIX}", timeout_s=0):
        pass


# holds the build lock at argv[2] until killed, with build_lock.py loaded alone from argv[1]
# (importing the package would import torch: seconds)
_LOCK_HOLDER = """
import importlib.util, sys
from pathlib import Path
spec = importlib.util.spec_from_file_location("build_lock", sys.argv[1])
build_lock = importlib.util.module_from_spec(spec)
spec.loader.exec_module(build_lock)
with build_lock.held(Path(sys.argv[2]), timeout_s=0):
    print("held", flush=True)
    sys.stdin.read()
"""


@pytest.fixture
def lock_holder(tmp_path):
    """A live process holding the build lock of this CPU's build under tmp_path."""
    lock = tmp_path / f"starnetd_kernels_{native.build_digest()}{native.LOCK_SUFFIX}"
    holder = subprocess.Popen(
        [sys.executable, "-c", _LOCK_HOLDER, native.build_lock.__file__, str(lock)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = holder.stdout.readline()  # type: ignore[union-attr]
        assert line == "held\n", holder.communicate()
        yield holder, lock
    finally:
        holder.kill()
        holder.communicate()


def test_a_build_lock_held_by_a_killed_process_is_taken_over(monkeypatch, tmp_path, lock_holder):
    """flock: the kernel releases the lock when its holder dies, SIGKILL included."""
    holder, lock = lock_holder
    assert lock.read_text().strip() == str(holder.pid)
    holder.send_signal(signal.SIGKILL)
    assert holder.wait(timeout=30) == -signal.SIGKILL
    builds = _fake_builds(monkeypatch, tmp_path)
    # a build that waited here would fail, not hang the test
    monkeypatch.setattr(native, "LOCK_TIMEOUT_S", 0.0)
    built = native._build.__wrapped__()
    assert isinstance(built, types.ModuleType), built
    assert len(builds) == 1
    assert lock.read_text() == ""  # released by the build, no pid left in it


def test_a_build_lock_held_by_a_live_process_fails_after_the_timeout(
    monkeypatch, tmp_path, lock_holder, caplog
):
    """A holder that never finishes: the waiter says once why it waits, then fails naming the
    lock and its holder; load() raises that as NativeUnavailable (the daemon's start-up: the
    ATen path for "auto", EXIT_CONFIG for "native"), never hangs."""
    holder, lock = lock_holder
    with (
        caplog.at_level(logging.INFO, logger=native.build_lock.__name__),
        pytest.raises(native.build_lock.LockTimeout) as failed,
        native.build_lock.held(lock, timeout_s=0.5, poll_s=0.05),
    ):
        pytest.fail("the lock is held by another process")
    assert str(lock) in str(failed.value) and f"pid {holder.pid}" in str(failed.value)
    waiting = [r.getMessage() for r in caplog.records if "waiting" in r.getMessage()]
    assert len(waiting) == 1 and f"pid {holder.pid} holds {lock}" in waiting[0], waiting
    builds = _fake_builds(monkeypatch, tmp_path)
    monkeypatch.setattr(native, "LOCK_TIMEOUT_S", 0.0)
    unavailable = native._build.__wrapped__()
    assert isinstance(unavailable, native.NativeUnavailable)
    assert "LockTimeout" in str(unavailable) and f"pid {holder.pid}" in str(unavailable)
    assert builds == [] and holder.poll() is None  # the holder's build left alone


def test_kernels_with_an_openmp_runtime_of_their_own_are_refused(native_kernels):
    """The real build shares torch's thread count; one that does not (a second OpenMP runtime,
    sized apart from torch.set_num_threads) is refused with the reason."""
    native._check_runtime(native_kernels)  # the build here: torch's runtime
    stray = types.ModuleType("stray")
    stray.openmp_threads = lambda: 16  # type: ignore[attr-defined]
    threads = torch.get_num_threads()
    with pytest.raises(native.NativeUnavailable, match="OpenMP runtime is not torch's"):
        native._check_runtime(stray)
    assert torch.get_num_threads() == threads  # left as it was


def test_auto_falls_back_to_aten_where_nothing_builds(monkeypatch, zara1_model):
    monkeypatch.setattr(native, "_build", lambda: native.NativeUnavailable("no g++ here"))
    assert native.resolve("auto") is None and native.resolve("aten") is None
    with pytest.raises(native.NativeUnavailable, match="no g\\+\\+ here"):
        native.resolve("native")
    assert native.describe("auto") == {
        "setting": "auto",
        "running": "aten",
        "unavailable": "no g++ here",
    }
    assert SceneEngine(zara1_model, EngineConfig()).kernels is None
    with pytest.raises(native.NativeUnavailable):
        SceneEngine(zara1_model, EngineConfig(decoder_kernels="native"))
    with pytest.raises(ValueError, match="decoder_kernels must be one of"):
        native.resolve("fast")


def test_the_engine_predicts_the_same_on_either_path(zara1_model, native_kernels):
    """Both fused paths against the reference step functions on a synthetic crowd 20 m from
    the origin, where float32 steps are ~2e-6 m: measured, both paths' worst point is 1.2e-4
    m from the reference (the same point), their mean 1.5e-7 (ATen) and 2.2e-7 (native)."""

    def predictions(kernels: str, fused: bool = True):
        cfg = EngineConfig(decoder_kernels=kernels, decoder_gemm="float32")
        engine = SceneEngine(zara1_model, cfg, fused=fused)
        scene, out = WalkerScene(30, seed=3), []
        for k in range(12):
            out += [p.samples for p in engine.push(*scene.frame(k)).predictions]
        return engine.kernels, np.stack(out)

    (_, reference), (aten_module, aten) = predictions("aten", fused=False), predictions("aten")
    native_module, fast = predictions("native")
    assert aten_module is None and native_module is native_kernels
    assert native.describe("auto")["running"] == "native"
    assert reference.shape == fast.shape and reference.shape[0] >= 10
    for path in (aten, fast):
        error = np.abs(path - reference)
        assert error.max() < 3e-4 and error.mean() < 1e-6, (error.max(), error.mean())


@pytest.mark.parametrize("weighted", [False, True])
def test_the_native_summary_is_the_wires_in_float64(native_kernels, weighted):
    """kernels.summarize (the engine's, with its tick) against wire.messages.summarize of the
    same float32 samples in float64, 200 m from the origin: within a float32 rounding of the
    result (its sums are float64). Shapes it cannot summarise are refused."""
    rng = np.random.default_rng(7)
    samples = (rng.normal(size=(20, 12, 30, 2)) * 3 + [200.0, -150.0]).astype(np.float32)
    weights = rng.random((30, 20)).astype(np.float32) if weighted else None
    given = None if weights is None else torch.from_numpy(weights)
    mean, cov = native_kernels.summarize(torch.from_numpy(samples), given)
    ref_mean, ref_cov = summarize(samples.astype(np.float64), weights)
    assert mean.shape == (30, 12, 2) and cov.shape == (30, 12, 3)
    assert np.abs(mean.numpy() - ref_mean).max() < 1.6e-5  # a float32 ulp at 200 m
    np.testing.assert_allclose(cov.numpy(), ref_cov, rtol=1e-6, atol=1e-6)
    # the engine's samples: a [K, T, N, 2] view of its [T, K, N, 2] rollout, read by strides
    strided = torch.from_numpy(samples.transpose(1, 0, 2, 3).copy()).transpose(0, 1)
    assert not strided.is_contiguous()
    for got, want in zip(native_kernels.summarize(strided, given), (mean, cov), strict=True):
        torch.testing.assert_close(got, want, atol=0, rtol=0)
    for bad in (torch.ones(30, 19), torch.ones(30, 20, dtype=torch.float64)):
        with pytest.raises(RuntimeError, match="summarize: weights"):
            native_kernels.summarize(torch.from_numpy(samples), bad)
    with pytest.raises(RuntimeError, match="summarize: samples"):
        native_kernels.summarize(torch.from_numpy(samples[..., :1].copy()))


def test_the_engine_summarises_its_tick_on_the_native_path_only(native_kernels):
    """With native kernels each TickPrediction carries the summary of its samples under its
    weights (models/best.pt has learned hypotheses), which the daemon sends; on the ATen path
    it carries none and the encode computes it."""
    model, _ = load_model(Path(__file__).resolve().parents[2] / "models" / "best.pt")
    summaries, samples = {}, {}
    for kernels in ("native", "aten"):
        scene = WalkerScene(12, seed=4)  # its own: a scene's jitter draws on as frames are made
        # float32 on both paths: bfloat16's differ by their rounding (a CPU with AMX)
        cfg = EngineConfig(samples=20, decoder_kernels=kernels, decoder_gemm="float32")
        engine = SceneEngine(model, cfg)
        preds = [p for k in range(10) for p in engine.push(*scene.frame(k)).predictions]
        assert len(preds) >= 8
        summaries[kernels] = [p.summary for p in preds]
        samples[kernels] = [p.samples for p in preds]
        if kernels == "aten":
            continue
        for p in preds:
            assert p.weights is not None
            # a view of the track-major rows the full and compact tiers send (track_major)
            assert p.samples.transpose(2, 0, 1, 3).flags.c_contiguous
            mean, cov = summarize(p.samples.astype(np.float64), p.weights)
            assert np.abs(p.summary[0] - mean).max() < 1e-5
            np.testing.assert_allclose(p.summary[1], cov, rtol=1e-5, atol=1e-6)
    assert all(s is None for s in summaries["aten"])
    # the same samples either way (float rounding: test_the_engine_predicts_the_same_on_either_path)
    for native_p, aten_p in zip(samples["native"], samples["aten"], strict=True):
        assert np.abs(native_p - aten_p).max() < 3e-4


def _abused_walkers(n: int, frames: int, seed: int):
    """WalkerScene frames with holes: some people unseen for a tick or two (bridged), one for
    long enough to restart, everyone gone for one frame (a tick of N = 0), a late arrival."""
    scene, rng = WalkerScene(n, seed=seed), np.random.default_rng(seed)
    for k in range(frames):
        stamp, dets = scene.frame(k)
        if k == 7:
            dets = []
        else:
            dets = [d for d in dets if not (d[0] == 0 and 3 <= k <= 5)]  # a restart
            dets = [d for d in dets if d[0] != 1 or k >= 5]  # arrives late
            dets = [d for d in dets if rng.random() > 0.15]  # short gaps, bridged
        yield stamp, dets


@pytest.mark.parametrize(
    "kw",
    [
        dict(),  # the paper's model: world frame, q = r * W5 u (the stream term)
        dict(hub_input="bump"),
        dict(host_frame="agent"),
        dict(host_frame="agent", hub_input="bump"),
        dict(host_frame="agent", hub_input="bump", agent_feature="bump"),
        # other sizes: a message of 16 (narrower than the GEMM's tiles: MKL's path)
        dict(
            host_frame="agent",
            agent_feature="bump-gated",
            crowd_embed=32,
            hub_hidden=24,
            agent_embed=16,
        ),
        # learned hypotheses (their weights from the native weight head), heading frame
        dict(
            host_frame="agent",
            hub_input="bump",
            agent_feature="bump",
            hypotheses=4,
            decoder_frame="heading",
        ),
        # the local neighbour feature (these frames hold some 20 pairs of walkers within its 3 m)
        dict(
            host_frame="agent",
            hub_input="bump",
            agent_feature="local",
            hypotheses=4,
            decoder_frame="heading",
        ),
    ],
    ids=[
        "paper",
        "paper-bump",
        "agent-frame",
        "agent-frame-bump",
        "per-agent",
        "gated-sizes",
        "hypotheses",
        "local",
    ],
)
def test_the_engine_tick_is_the_same_on_either_path(native_kernels, kw):
    """The native hub and encoder tick (model/fused.py NativeEncoder) and the step functions
    give the same predictions and leave the same state, through gaps that are bridged, a
    restart and a tick where nobody is seen; both against the reference decoder."""
    from starnetd.config import ModelConfig
    from starnetd.model.starnet import StarNet

    torch.manual_seed(5)
    model = StarNet(ModelConfig(**kw)).eval()
    with torch.no_grad():
        # positions here reach 60 m: at init's scale the gates saturate (the sigmoids then
        # run through float32 denormals, 100x slower) and the bumps read 0
        # (not the local feature's phi: it reads offsets / R and displacements, bounded)
        local = model.cfg.agent_feature == "local"
        agent_embed = None if local else getattr(model, "agent_embed", None)
        for embed in (model.host_embed, model.crowd_embed, agent_embed):
            if embed is not None:
                embed.weight.mul_(0.05)
        if model.per_agent:  # Wm starts at 0: give the feature a say
            model.agent_out.weight.normal_(0, 0.3)
    cfg = dict(samples=4, max_gap_ticks=1, decoder_gemm="float32")
    engines = {
        "reference": SceneEngine(model, EngineConfig(**cfg, decoder_kernels="aten"), fused=False),
        "aten": SceneEngine(model, EngineConfig(**cfg, decoder_kernels="aten")),
        "native": SceneEngine(model, EngineConfig(**cfg, decoder_kernels="native")),
    }
    assert engines["native"].native_tick and not engines["aten"].native_tick
    native_engine, aten_engine = engines["native"], engines["aten"]
    out: dict = {name: [] for name in engines}
    for stamp, dets in _abused_walkers(12, 24, seed=2):
        for name, engine in engines.items():
            result = engine.push(stamp, dets)
            assert result.accepted, result.detail
            out[name] += [(p.track_ids, p.samples, p.weights) for p in result.predictions]
        for buffer in _STATE:  # after every tick, the empty one too
            torch.testing.assert_close(
                getattr(native_engine, buffer), getattr(aten_engine, buffer), atol=2e-5, rtol=1e-5
            )
    assert native_engine.counters == aten_engine.counters
    counters = native_engine.counters
    assert counters["ticks_bridged"] > 0 and counters["tracks_restarted"] > 0
    assert len(out["native"]) >= 15
    for name in ("aten", "native"):
        for (ids, got, weights), (ref_ids, ref, ref_weights) in zip(
            out[name], out["reference"], strict=True
        ):
            assert ids == ref_ids
            assert np.abs(got - ref).max() < 1e-4, name
            assert (weights is None) == (ref_weights is None) == (not model.cfg.hypotheses)
            if weights is not None:
                np.testing.assert_allclose(weights, ref_weights, atol=1e-6, rtol=1e-5)


# the engine's state that a tick writes
_STATE = ("_enc_h", "_enc_c", "_enc_o", "_hub_h", "_hub_c", "_origin", "_r_hist", "_agent_crowd")


@pytest.mark.parametrize("windows", [40, 1])
@pytest.mark.parametrize(
    "name, step_dtype",
    [
        ("best.pt", torch.float32),
        ("starnet-zara1.pt", torch.float32),
        ("lstm-zara1.pt", torch.float32),
        ("best.pt", torch.bfloat16),
    ],
)
def test_a_rollout_split_over_threads_by_samples_is_the_one_part_rollout(
    zara1_test, native_kernels, name, step_dtype, windows
):
    """The native rollout runs its samples in parts, one per thread, from a grain of 16 rows:
    at two threads the agents of 40 windows, and of one, are split (K = 20), at one they are
    not. In bfloat16 each part calls the step GEMM (MKL's, where kernels.cpp finds it) from
    inside the parallel region."""
    model, _ = load_model(Path(__file__).resolve().parents[2] / "models" / name)
    b = collate(data.windows(zara1_test)[:windows])
    if windows == 1:  # a small crowd: one part under a grain of 256 rows, two under 16's
        assert b.agent_key.shape[0] * 20 < 256
    z = decoder_latent(model, 0, b.agent_key, b.agent_tick, 20)
    threads = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            with torch.inference_mode():
                rollout = select_rollout(model, True, step_dtype, kernels=native_kernels)
                out[n] = model(b, z, 12, rollout=rollout)
    finally:
        torch.set_num_threads(threads)
    with torch.no_grad():
        reference = model(b, z, 12, rollout=select_rollout(model, fused=False))
    if step_dtype == torch.float32:
        torch.testing.assert_close(out[2], out[1], atol=1e-5, rtol=0)  # MKL blocks parts apart
        torch.testing.assert_close(out[2], reference, atol=1e-4, rtol=0)
        return
    # bfloat16: a float32 difference in a GEMM's blocking may flip one rounding of h, carried
    apart = (out[2] - out[1]).norm(dim=-1)
    error = (out[2] - reference).norm(dim=-1)
    assert float(apart.mean()) < 1e-5 and float(apart.max()) < 5e-3, apart.max()
    assert 0 < float(error.mean()) < 0.01 and float(error.max()) < 0.1, error.max()


def test_the_bfloat16_gemm_a_rollout_step_runs_keeps_its_product_float32(native_kernels):
    """MKL's bfloat16 GEMM where kernels.cpp finds it (the pinned torch has it); a product of
    bfloat16 numbers is exact in float32, so only the sum's order separates it from float32."""
    if native_kernels.bfloat16_gemm() != "mkl":
        with pytest.raises(RuntimeError, match="no MKL bfloat16 GEMM"):
            native_kernels.use_bfloat16_gemm("mkl")
        return
    torch.manual_seed(0)
    a = torch.randn(300, 64).to(torch.bfloat16)
    b = torch.randn(64, 256).to(torch.bfloat16)
    out = torch.empty(300, 256)
    native_kernels.bfloat16_mm(out, a, b)
    torch.testing.assert_close(out, a.float() @ b.float(), atol=1e-4, rtol=1e-5)
    with pytest.raises(RuntimeError, match="bfloat16_mm"):
        native_kernels.bfloat16_mm(out, a.float(), b)


def test_a_threads_openmp_helpers_go_to_sched_idle_and_back(native_kernels, sched_idle_threads):
    """helpers_sched_idle(True): the calling thread's team but itself at SCHED_IDLE;
    (False): back, set by their ids. On a thread of its own: its own team (libgomp's pool is
    per calling thread), so the test's thread and other tests' teams are left alone."""
    assert sched_idle_reversible(), "needs CAP_SYS_NICE or RLIMIT_NICE 20 (ulimit -e 20)"
    seen: dict = {}

    def team_of_three() -> None:
        threads = torch.get_num_threads()
        torch.set_num_threads(3)  # also torch's process default: restored below
        try:
            team(seen)
        finally:
            torch.set_num_threads(threads)

    def team(seen: dict) -> None:
        before = sched_idle_threads()
        seen["failed"] = native_kernels.helpers_sched_idle(True)
        seen["idle"] = sched_idle_threads() - before
        seen["again"] = native_kernels.helpers_sched_idle(True)  # idempotent
        seen["idle_again"] = sched_idle_threads() - before
        seen["back_failed"] = native_kernels.helpers_sched_idle(False)
        seen["after"] = sched_idle_threads() - before
        seen["caller"] = threading.get_native_id()

    thread = threading.Thread(target=team_of_three)
    thread.start()
    thread.join()
    assert seen["failed"] == 0 and seen["again"] == 0 and seen["back_failed"] == 0, seen
    assert len(seen["idle"]) == 2 and seen["caller"] not in seen["idle"], seen
    assert seen["idle_again"] == seen["idle"]
    assert seen["after"] == set(), seen


def test_keep_awake_runs_its_regions_for_as_long_as_asked_and_says_how_long(native_kernels):
    took_us = native_kernels.keep_awake(2000)
    assert 2000 <= took_us < 60_000_000, took_us  # its own clock: at least the time asked
