"""Helpers shared by the tests that talk to a daemon over real Zenoh sessions."""

from __future__ import annotations

import json

import zenoh


def get_status(session: zenoh.Session, instance: str, timeout_s: float = 3.0) -> dict:
    """The status JSON of one daemon (its queryable starnet/status/<instance>)."""
    for r in session.get(f"starnet/status/{instance}", timeout=timeout_s):
        if r.ok:
            return json.loads(r.ok.payload.to_string())
    raise AssertionError(f"no status reply from {instance}")
