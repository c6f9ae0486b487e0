"""Recordings of what went over the bus, and the ground truth they carry.

Format (written by ``starnetd demo --record``): a file of concatenated msgpack maps
``{"key": str, "payload": bytes}``, one per Zenoh sample, in the order they were sent or
received: detection payloads from ``starnet/det/<scene>`` (what the tracker published) and
prediction payloads from ``starnet/pred/<scene>`` (what a subscriber received), both exactly as
on the wire. The detections give the observed past and the actual future of each prediction.
"""

from __future__ import annotations

import os

import msgpack
import numpy as np

from starnetd.wire.messages import Predictions


def read_recording(stream_file) -> list[tuple[str, bytes]]:
    """[(key, payload)] of a recording, in file order."""
    out = []
    with open(stream_file, "rb") as f:
        for i, entry in enumerate(msgpack.Unpacker(f, raw=False)):
            if (
                not isinstance(entry, dict)
                or not isinstance(entry.get("key"), str)
                or not isinstance(entry.get("payload"), bytes)
            ):
                raise ValueError(
                    f'{os.fspath(stream_file)}: entry {i} is not {{"key": str, "payload": bytes}}'
                )
            out.append((entry["key"], entry["payload"]))
    return out


def write_recording(stream_file, entries) -> int:
    """Write [(key, payload)] as a recording; -> entries written."""
    n = 0
    with open(stream_file, "wb") as f:
        for key, payload in entries:
            f.write(msgpack.packb({"key": key, "payload": bytes(payload)}, use_bin_type=True))
            n += 1
    return n


class GroundTruth:
    """Where every track was at each frame time: {stamp: {track_id: (x, y)}}.

    Stamps are keyed to the millisecond, so tick k of a 0.4 s model (k * 0.4 s) finds the frame
    a tracker stamped k * 0.4 s however the two floats were computed.
    """

    def __init__(self):
        self._frames: dict[int, dict] = {}

    @staticmethod
    def _key(stamp_s: float) -> int:
        return round(stamp_s * 1000.0)

    def add(self, stamp_s: float, ids, xy) -> None:
        """ids [N]; xy [N, 2] metres."""
        self._frames[self._key(stamp_s)] = dict(
            zip(ids, np.asarray(xy, dtype=np.float64), strict=True)
        )

    def __len__(self) -> int:
        return len(self._frames)

    def path(self, track_id, stamps_s, prefix: bool = False) -> np.ndarray:
        """[n, 2] positions of a track at the given stamps, skipping those where it is absent;
        prefix=True stops at the first absence instead (a future known only up to then)."""
        out = []
        for stamp in stamps_s:
            xy = self._frames.get(self._key(stamp), {}).get(track_id)
            if xy is None:
                if prefix:
                    break
                continue
            out.append(xy)
        return np.array(out, dtype=np.float64).reshape(-1, 2)


def future_stamps(p: Predictions) -> list[float]:
    """The stamps of a decoded prediction's steps: step j is at (tick + j + 1) * dt_s."""
    return [(p.tick + j + 1) * p.dt_s for j in range(p.pred_len)]


def complete_futures(p: Predictions, truth: GroundTruth) -> int:
    """How many of a prediction's tracks are known at every one of its future steps."""
    stamps = future_stamps(p)
    return sum(len(truth.path(tid, stamps, prefix=True)) == len(stamps) for tid in p.ids)
