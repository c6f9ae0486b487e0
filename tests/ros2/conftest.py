"""Real Zenoh sessions on loopback (explicit TCP endpoints, multicast scouting off) and
zenoh-ros2-sdk, an independent Python implementation of rmw_zenoh's conventions, to check ours.
"""

from __future__ import annotations

import pytest
from ros2_helpers import open_peer, write_msg_dir  # tests/ros2 is on sys.path (prepend mode)
from zenoh_ros2_sdk import message_registry
from zenoh_ros2_sdk.session import ZenohSession

from starnetd.tools.loopback import free_port


@pytest.fixture(scope="module")
def bus():
    """Our session (what the daemon's would be), listening on a free loopback port."""
    port = free_port()
    session = open_peer(listen=f"tcp/127.0.0.1:{port}")
    try:
        yield session, port
    finally:
        session.close()


@pytest.fixture(scope="module")
def sdk(bus, tmp_path_factory):
    """zenoh-ros2-sdk's (singleton) session, connected to ours, with a local messages dir."""
    _, port = bus
    messages = write_msg_dir(tmp_path_factory.mktemp("msg"), "jazzy")
    saved = message_registry._registry
    message_registry._registry = message_registry.MessageRegistry(str(messages))
    assert ZenohSession._instance is None, "another test left zenoh-ros2-sdk's session open"
    session = ZenohSession.get_instance("127.0.0.1", port)
    try:
        yield session
    finally:
        session.close()
        message_registry._registry = saved
