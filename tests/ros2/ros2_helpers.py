"""Helpers of the ROS 2 tests: loopback sessions, a waiting inbox, and .msg files for
zenoh-ros2-sdk.

zenoh-ros2-sdk reads .msg files from a messages directory and would clone them from Git when
one is missing (no network here): ``write_msg_dir`` writes every definition it needs from
rosbags' typestore, so it never tries.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import zenoh
from rosbags.typesys.store import Nodetype

from starnetd.ros2 import naming

SDK_TYPES = (
    "visualization_msgs/msg/MarkerArray",
    "trajectory_msgs/msg/MultiDOFJointTrajectory",
    "tf2_msgs/msg/TFMessage",
)


def write_msg_dir(root: Path, distro: str, typenames=SDK_TYPES) -> Path:
    """<root>/<package>/msg/<Name>.msg for each type and every type it uses, from rosbags."""
    store = naming.typestore(distro)

    def spelled(kind, spec) -> str:
        if kind == Nodetype.NAME:
            return spec
        if kind == Nodetype.BASE:
            base, bound = spec
            return f"{base}<={bound}" if bound else base
        (inner_kind, inner), length = spec
        suffix = f"[{length}]" if kind == Nodetype.ARRAY else (f"[<={length}]" if length else "[]")
        return spelled(inner_kind, inner) + suffix

    todo, done = list(typenames), set()
    while todo:
        typename = todo.pop()
        if typename in done:
            continue
        done.add(typename)
        consts, fields = store.fielddefs[typename]
        lines = [f"{kind} {name}={value}" for name, kind, value in consts]
        for name, (kind, spec) in fields:
            lines.append(f"{spelled(kind, spec)} {name}")
            inner = spec[0] if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) else (kind, spec)
            if inner[0] == Nodetype.NAME:
                todo.append(inner[1])
        package, msg, name = typename.split("/")
        path = root / package / msg / f"{name}.msg"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines) + "\n")
    return root


def open_peer(listen: str | None = None, connect: str | None = None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([listen or "tcp/127.0.0.1:0"]))
    conf.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class Inbox:
    """Whatever a callback hands over, and a way to wait for enough of it."""

    def __init__(self):
        self.items: list = []
        self._cond = threading.Condition()

    def __call__(self, *item) -> None:
        with self._cond:
            self.items.append(item[0] if len(item) == 1 else item)
            self._cond.notify_all()

    def wait_for(self, predicate, timeout_s: float = 10.0, poke=None) -> bool:
        """Until predicate(items) holds; ``poke()`` (e.g. publish again) runs every 0.1 s, as
        discovery between sessions takes an unknown while."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                if predicate(self.items):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
            if poke is not None:
                poke()
            with self._cond:
                self._cond.wait(min(0.1, max(left, 0)))
