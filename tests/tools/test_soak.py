"""A short soak (issue 11): 20,000 hostile messages through a real daemon while a good scene
streams. The full-size figures are `starnetd soak --messages 1000000` (BENCHMARKS.md)."""

from __future__ import annotations

import pytest

from starnetd.tools.soak import CATEGORIES, SoakConfig, run_soak

pytestmark = pytest.mark.slow


def test_a_short_soak_keeps_the_daemon_alive_and_accounts_for_every_message():
    # at least 25 good frames whatever the machine's speed (an AMX machine sent the 20,000
    # hostile messages within 7), the last of them after the hostile messages; half of them
    # the warm-up (the RSS check below)
    cfg = SoakConfig(messages=20_000, seed=0, min_good_frames=25, warmup_fraction=0.5)
    r = run_soak(cfg, progress=lambda m: None)
    shown = ("died", "daemon_exceptions", "rejected", "good_ticks_missed")
    diagnosis = {k: r.get(k) for k in shown}

    assert r["alive"], diagnosis
    assert r["hostile"] == 20_000
    assert set(CATEGORIES) <= set(r["sent_by_category"])
    # Nothing lost on the way (everything was published with BLOCK) or inside the daemon.
    assert r["frames_received"] == r["messages"], diagnosis
    assert r["internal_errors"] == 0, diagnosis
    # held: far from their scene's clock, neither taken nor refused yet (frames_held)
    assert r["accepted"] + r["rejected_total"] + r["held"] == r["messages"], diagnosis
    assert r["accepted"] > r["good_frames"] and len(r["rejected"]) >= 8, diagnosis

    # A run this short has 25-100 good ticks, so 99 % would mean none missed. The daemon
    # misses one by design when a frame waits longer than a tick (0.4 s) behind others: it
    # then predicts the newer frame. A stall that long happens on a loaded 2-core CI box with
    # the pacing's backlog of ~50 ms, rarely; so one missed tick is allowed, 1 % beyond 100.
    missed = r["good_ticks_expected"] - r["good_ticks_predicted"]
    assert r["good_ticks_expected"] >= 10, r
    assert missed <= max(1, r["good_ticks_expected"] // 100), diagnosis

    # Generous: the daemon's steady state (about 420 MB, BENCHMARKS.md "Soak") is reached in
    # the warm-up of 10,000 messages; what the rest adds is allocator noise, not a leak.
    # Measured with both cores loaded: 6 and 18 MB. (The default warm-up, a tenth here, ended
    # some 50 MB short of the steady state: 35-53 MB of "growth", which once failed this.) A
    # smoke check over 10,000 messages: the leak check is the soak of BENCHMARKS.md (1,000,000
    # messages, growth <= 20 MB).
    assert r["rss_growth_mb"] is not None and r["rss_growth_mb"] <= 50.0, r
