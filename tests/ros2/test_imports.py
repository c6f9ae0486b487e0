"""starnetd.ros2 stays light: a robot-side or daemon-side import pulls no torch and none of
the daemon's own layers (the package may import zenoh, numpy, rosbags, xxhash, starnetd.wire
and starnetd.config)."""

from __future__ import annotations

import subprocess
import sys

FORBIDDEN = ("torch", "starnetd.serve", "starnetd.engine", "starnetd.model",
             "starnetd.research", "starnetd.tools", "starnetd.cli")  # fmt: skip


def test_importing_starnetd_ros2_pulls_nothing_forbidden():
    code = (
        "import sys, starnetd.ros2\n"
        f"bad = [m for m in sys.modules if m.startswith({FORBIDDEN!r})]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
