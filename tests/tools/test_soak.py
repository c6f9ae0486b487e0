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
    shown = ("died", "daemon_exceptions", "rejected", "good_ticks_missed", "skipped_decodes")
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

    # The daemon misses a good tick only by design: when the tick's frame waited longer than
    # a tick (0.4 s) behind others, and a newer frame completing a later tick was waiting, it
    # skips the older frame's decode and predicts the newer (status skipped_decodes). How
    # often that happens is the machine's speed (a stall on a loaded 2-core box), so each
    # missed tick must be such a skip, not fewer than 1 % of them missed (the full soak's
    # 99.9 % figure is BENCHMARKS.md's).
    missed = r["good_ticks_expected"] - r["good_ticks_predicted"]
    assert r["good_ticks_expected"] >= 10, r
    assert 0 <= missed <= r["skipped_decodes"], diagnosis

    # Generous: the daemon's steady state (about 420 MB, BENCHMARKS.md "Soak") is reached in
    # the warm-up of 10,000 messages; what the rest adds is allocator noise, not a leak.
    # Measured with both cores loaded: 6 and 18 MB. (The default warm-up, a tenth here, ended
    # some 50 MB short of the steady state: 35-53 MB of "growth", which once failed this.) A
    # smoke check over 10,000 messages: the leak check is the soak of BENCHMARKS.md (1,000,000
    # messages, growth <= 20 MB).
    assert r["rss_growth_mb"] is not None and r["rss_growth_mb"] <= 50.0, r
