"""What the ROS 2 side costs a tick (`starnetd bench --ros2`): the encode of each topic's CDR
and its bytes, for walker scenes of 10 and 100 tracks, K = 20, T = 12, at 5 and 20 samples
drawn. The encodes run on the ROS 2 side's own thread, but in Python: their time is also
time the workers wait for the interpreter."""

from __future__ import annotations

import functools

import numpy as np

from starnetd.engine.cpu import cpu_info
from starnetd.ros2 import cdr
from starnetd.tools.bench import _median_us, cpu_line


def ros2_figures(repeats: int = 20, sizes=(10, 100), drawn=(5, 20)) -> dict:
    rng = np.random.default_rng(0)
    K, T = 20, 12
    rows = []
    for n in sizes:
        positions = rng.normal(size=(n, 2)) * 5
        samples = positions[None, None] + rng.normal(size=(K, T, n, 2)).cumsum(axis=1) * 0.3
        mean = samples.mean(axis=0).transpose(1, 0, 2)  # [N, T, 2]
        common = dict(ids=list(range(n)), positions=positions, stamp_s=1.7e9, frame_id="map")
        for d in drawn:
            markers = _median_ms(
                functools.partial(
                    cdr.encode_markers, "jazzy", samples=samples, mean=mean, lifetime_s=1.0,
                    samples_drawn=d, weights=rng.random(K), **common,
                ),
                repeats,
            )  # fmt: skip
            planner = _median_ms(
                functools.partial(cdr.encode_planner, "jazzy", mean=mean, dt_s=0.4, **common),
                repeats,
            )
            rows.append({"tracks": n, "samples_drawn": d, "markers": markers, "planner": planner})
    return {"cpu": cpu_info(), "samples": K, "steps": T, "rows": rows}


def _median_ms(encode, repeats: int) -> dict:
    return {"ms": round(_median_us(encode, repeats) / 1e3, 2), "bytes": len(encode())}


def format_ros2(r: dict) -> str:
    lines = [
        f"K = {r['samples']}, T = {r['steps']}, one thread; {cpu_line(r['cpu'])}",
        "",
        "| tracks | samples drawn | MarkerArray ms | MarkerArray KB | planner ms | planner KB |",
        "|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        m, p = row["markers"], row["planner"]
        lines.append(
            f"| {row['tracks']} | {row['samples_drawn']} | {m['ms']:.2f} | "
            f"{m['bytes'] / 1000:.0f} | {p['ms']:.2f} | {p['bytes'] / 1000:.0f} |"
        )
    return "\n".join(lines)
