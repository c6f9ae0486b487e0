"""The worker's inbox: bounded, arrival order, and a scene that takes most of its worker waits.

The scenes' use of the worker is charged by hand on a fake clock here, so that what is heavy is
exact; test_supervision's daemon test charges it from real handling."""

from __future__ import annotations

import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from starnetd.serve.inbox import HEAVY_SHARE, USAGE_HALF_LIFE_S, USAGE_SCENES, Inbox, SceneUsage


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def drain(inbox: Inbox) -> list[tuple[str, bytes]]:
    order = []
    while (item := inbox.get(0)) is not None:
        order.append(item[0][:2])
    return order


def busy(clock: FakeClock, inbox: Inbox, scene: str, seconds: float, share: float) -> None:
    """``seconds`` of the worker's time pass, ``share`` of it spent on ``scene``'s frames."""
    for _ in range(int(seconds * 10)):
        clock.now += 0.1
        inbox.charge(scene, 0.1 * share)


def test_the_inbox_is_bounded_in_frames_and_in_bytes_and_can_apply_backpressure():
    stopping = threading.Event()
    inbox = Inbox(frames=3, max_bytes=100, block=False, stopping=stopping)
    assert inbox.put("a", b"x" * 60) and not inbox.put("a", b"x" * 60)  # 120 bytes > 100
    assert inbox.put("a", b"x" * 10) and inbox.put("b", b"x" * 10)
    assert not inbox.put("b", b"x")  # 4 frames > 3
    assert inbox.refused == {"inbox_bytes_full": 1, "inbox_full": 1}
    assert inbox.get(0.1)[0][:2] == ("a", b"x" * 60)
    big = Inbox(frames=1, max_bytes=100, block=False, stopping=stopping)
    assert big.put("a", b"x" * 500)  # one frame over the byte limit is let in when alone

    blocking = Inbox(frames=1, max_bytes=100, block=True, stopping=stopping)
    assert blocking.put("a", b"1")
    entered, done = threading.Event(), threading.Event()
    threading.Thread(
        target=lambda: (entered.set(), blocking.put("a", b"2"), done.set()), daemon=True
    ).start()
    assert entered.wait(10) and not done.wait(0.3)  # held while full: backpressure
    assert not blocking.refused and len(blocking) == 1
    assert blocking.get(1.0)[0].payload == b"1"
    assert done.wait(10) and blocking.get(1.0)[0].payload == b"2" and not blocking.refused


def test_a_scenes_share_is_of_the_time_its_worker_had_decayed_alike():
    clock = FakeClock()
    usage = SceneUsage(clock)
    for _ in range(600):  # a minute: 30 % of the worker to a, 60 % to b
        clock.now += 0.1
        usage.charge("a", 0.03)
        usage.charge("b", 0.06)
    assert usage.share("a") == pytest.approx(0.3, rel=0.02)
    assert usage.share("b") == pytest.approx(0.6, rel=0.02)
    assert usage.heavy() == ["b"]
    clock.now += USAGE_HALF_LIFE_S  # idle for a half-life: the use halves, the window does not
    assert usage.share("b") == pytest.approx(0.3, rel=0.02)
    assert usage.heavy() == [] and usage.share("never") == 0.0
    for _ in range(300):  # now a takes 90 %: it overtakes b, which charges nothing more
        clock.now += 0.1
        usage.charge("a", 0.09)
    assert usage.heavy() == ["a"] and usage.share("b") < 0.1


def test_the_first_seconds_of_a_worker_count_as_its_whole_window():
    clock = FakeClock()
    usage = SceneUsage(clock)
    clock.now += 1.0
    usage.charge("a", 0.8)  # 0.8 s of the worker's first second, which decays to 0.93 s
    assert 0.8 < usage.share("a") < 0.9
    assert usage.heavy() == ["a"]


def test_a_flood_of_new_scene_names_is_remembered_within_bounds_and_hides_no_heavy_scene():
    """Admission takes any concrete name: three times USAGE_SCENES of them, each charged a
    little, keep the table within USAGE_SCENES (the least used forgotten) and the scene that
    takes 90 % of the worker, charged nothing meanwhile, among those kept and heavy."""
    clock = FakeClock()
    inbox = Inbox(
        frames=10, max_bytes=1 << 20, block=False, stopping=threading.Event(), clock=clock
    )
    busy(clock, inbox, "heavy", 10, share=0.9)
    for i in range(3 * USAGE_SCENES):
        clock.now += 1e-6
        inbox.charge(f"flood-{i}", 1e-7)
        assert len(inbox.usage._used) <= USAGE_SCENES
    assert inbox.heavy_scenes() == ["heavy"] and inbox.usage.share("heavy") > 0.85
    assert inbox.put("flood-1", b"x") and inbox.put("heavy", b"y")
    assert [f.scene for f in (inbox.get(0)[0], inbox.get(0)[0])] == ["flood-1", "heavy"]


def test_light_scenes_keep_arrival_order_however_many_names_they_use():
    # least-used-first put a flood spread over new names ahead of a healthy scene: no more
    clock = FakeClock()
    inbox = Inbox(
        frames=100, max_bytes=1 << 20, block=False, stopping=threading.Event(), clock=clock
    )
    busy(clock, inbox, "good", 10, share=0.3)
    puts = [("good", b"0"), ("junk-1", b"1"), ("junk-2", b"2"), ("good", b"3"), ("junk-3", b"4")]
    for scene, payload in puts:
        assert inbox.put(scene, payload)
    assert inbox.heavy_scenes() == []
    assert drain(inbox) == puts


def test_a_heavy_scenes_frames_wait_while_another_scene_has_one_and_keep_their_order():
    clock = FakeClock()
    inbox = Inbox(
        frames=100, max_bytes=1 << 20, block=False, stopping=threading.Event(), clock=clock
    )
    assert inbox.put("hog", b"h0")  # before it is heavy: its place in arrival order
    busy(clock, inbox, "hog", 10, share=0.9)
    assert inbox.usage.share("hog") > HEAVY_SHARE and inbox.heavy_scenes() == ["hog"]
    for scene, payload in [("hog", b"h1"), ("light", b"l0"), ("hog", b"h2"), ("light", b"l1")]:
        assert inbox.put(scene, payload)
    first = inbox.get(0)
    assert first[0][:2] == ("hog", b"h0")  # and its later frames wait, in order
    assert [f.payload for f in first[1]] == [b"h1", b"h2"]
    assert drain(inbox) == [("light", b"l0"), ("light", b"l1"), ("hog", b"h1"), ("hog", b"h2")]


def test_a_scene_no_longer_heavy_rejoins_arrival_order_once_its_frames_are_handled():
    clock = FakeClock()
    inbox = Inbox(
        frames=100, max_bytes=1 << 20, block=False, stopping=threading.Event(), clock=clock
    )
    busy(clock, inbox, "hog", 10, share=0.9)
    assert inbox.put("hog", b"h0")
    clock.now += 5 * USAGE_HALF_LIFE_S  # quiet since: light now
    assert inbox.heavy_scenes() == ["hog"]  # its frame still waits in its own queue
    assert inbox.put("hog", b"h1")  # behind h0, not ahead of it
    assert inbox.put("light", b"l0")
    assert drain(inbox) == [("light", b"l0"), ("hog", b"h0"), ("hog", b"h1")]
    assert inbox.heavy_scenes() == []
    assert inbox.put("hog", b"h2") and inbox.put("light", b"l1")
    assert drain(inbox) == [("hog", b"h2"), ("light", b"l1")]


def test_a_full_inbox_makes_room_for_another_scene_from_the_heavy_scenes_oldest_frame():
    clock = FakeClock()
    inbox = Inbox(frames=3, max_bytes=1 << 20, block=False, stopping=threading.Event(), clock=clock)
    busy(clock, inbox, "hog", 10, share=0.9)
    assert inbox.put("hog", b"h0") and inbox.put("hog", b"h1") and inbox.put("hog", b"h2")
    assert not inbox.put("hog", b"h3")  # its own frame finds the inbox full
    assert inbox.put("light", b"l0")  # h0 goes
    assert inbox.refused == {"inbox_full": 1, "inbox_full_heavy_scene": 1}
    assert len(inbox) == 3 and inbox.queued_bytes == 6
    assert drain(inbox) == [("light", b"l0"), ("hog", b"h1"), ("hog", b"h2")]

    # full of light frames, nothing heavy to refuse: the newcomer is refused, as before
    for payload in (b"a", b"b", b"c"):
        assert inbox.put("light", payload)
    assert not inbox.put("other", b"d")
    assert inbox.refused["inbox_full"] == 2


def test_a_scenes_waiting_frames_are_those_still_waiting_after_its_heavy_frame_is_displaced():
    clock = FakeClock()
    inbox = Inbox(frames=3, max_bytes=1 << 20, block=False, stopping=threading.Event(), clock=clock)
    assert inbox.put("hog", b"h0") and inbox.put("hog", b"h1")  # light yet: arrival order
    busy(clock, inbox, "hog", 10, share=0.9)
    assert inbox.put("hog", b"h2")  # heavy now: its own queue, and its newest
    assert inbox.put("light", b"l0")  # the inbox is full: h2 makes room
    assert inbox.refused == {"inbox_full_heavy_scene": 1}
    frame, waiting = inbox.get(0)
    assert frame.payload == b"h0" and [f.payload for f in waiting] == [b"h1"]  # h2 is gone
    assert inbox.waiting("hog") and inbox.get(0)[1] == () and not inbox.waiting("hog")


def test_no_frame_is_displaced_unless_that_makes_room():
    clock = FakeClock()
    inbox = Inbox(frames=10, max_bytes=10, block=False, stopping=threading.Event(), clock=clock)
    assert inbox.put("light", b"l" * 8)
    busy(clock, inbox, "hog", 10, share=0.9)
    assert inbox.put("hog", b"h") and inbox.put("hog", b"h")
    # 8 light bytes wait: refusing both heavy frames would not make room for 8 more
    assert not inbox.put("other", b"o" * 8)
    assert inbox.refused == {"inbox_bytes_full": 1} and len(inbox) == 3
    assert inbox.put("other", b"o")  # one heavy frame makes room for this one
    assert inbox.refused == {"inbox_bytes_full": 1, "inbox_full_heavy_scene": 1}


def test_a_blocking_inbox_never_refuses_a_heavy_scenes_frame_to_make_room():
    clock = FakeClock()
    inbox = Inbox(frames=1, max_bytes=1 << 20, block=True, stopping=threading.Event(), clock=clock)
    busy(clock, inbox, "hog", 10, share=0.9)
    assert inbox.put("hog", b"h0")
    entered, done = threading.Event(), threading.Event()
    threading.Thread(
        target=lambda: (entered.set(), inbox.put("light", b"l0"), done.set()), daemon=True
    ).start()
    assert entered.wait(10) and not done.wait(0.3)  # it waits for room, as lossless does
    assert not inbox.refused and len(inbox) == 1
    assert inbox.get(1.0)[0][:2] == ("hog", b"h0")
    assert done.wait(10) and inbox.get(1.0)[0][:2] == ("light", b"l0") and not inbox.refused


def waiting_frames(inbox: Inbox) -> list:
    """What the inbox holds, light frames first (its internals: the property below checks
    them against what went in and came out)."""
    return list(inbox._items) + [f for queue in inbox._heavy.values() for f in queue]


OPS = st.lists(
    st.tuples(
        st.sampled_from(["put", "put", "get", "charge"]),
        st.integers(0, 2),  # the scene
        st.integers(1, 8),  # a put's payload bytes
        st.floats(0.0, 0.2),  # seconds passed; a charge's share of them
    ),
    max_size=120,
)


@settings(max_examples=400, deadline=None)
@given(
    ops=OPS,
    capacity=st.integers(1, 5),
    max_bytes=st.sampled_from([12, 20, 1 << 20]),
    block=st.booleans(),
)
def test_the_inbox_keeps_each_scenes_order_serves_light_frames_first_and_loses_none(
    ops, capacity, max_bytes, block
):
    clock = FakeClock()
    stopping = threading.Event()
    if block:
        stopping.set()  # a full blocking inbox refuses at once then, as at shutdown
    inbox = Inbox(capacity, max_bytes, block, stopping, clock=clock)
    put_order: dict[bytes, int] = {}  # payload -> when it was put
    handled_last: dict[str, int] = {}
    accepted = handled = 0
    for step, (op, scene_index, size, seconds) in enumerate(ops):
        scene = f"s{scene_index}"
        before = waiting_frames(inbox)
        heavy_before = set(inbox._heavy)  # the scenes whose frames wait in their own queue
        light_head = inbox._items[0] if inbox._items else None
        displaced_before = inbox.refused["inbox_full_heavy_scene"]
        if op == "put":
            payload = f"{step}".encode().ljust(size, b".")
            taken = inbox.put(scene, payload)
            if taken:
                accepted += 1
                put_order[payload] = step
            gone = [f for f in before if f not in waiting_frames(inbox)]
            displaced = inbox.refused["inbox_full_heavy_scene"] - displaced_before
            # only a heavy scene's frames make room, only for another scene's, never blocking
            assert len(gone) == displaced
            assert all(f.scene != scene and f.scene in heavy_before for f in gone), gone
            assert not (block and displaced)
            assert taken or not displaced  # room made for nothing
        elif op == "get":
            item = inbox.get(0)
            if item is None:
                assert not before
                continue
            frame, later = item
            handled += 1
            if light_head is not None:
                assert frame is light_head  # the oldest light frame first, if one waits
            else:  # then the heavy frame that came first
                assert frame is min(before, key=lambda f: put_order[f.payload])
            order = put_order[frame.payload]
            assert order > handled_last.get(frame.scene, -1)  # the scene's own order
            handled_last[frame.scene] = order
            left = [f for f in waiting_frames(inbox) if f.scene == frame.scene]
            # the scene's frames still waiting, in the order they will be taken: its own
            expected = sorted(left, key=lambda f: put_order[f.payload])
            assert len(later) == len(expected)
            assert all(a is b for a, b in zip(later, expected, strict=True))
            # nothing older of the scene was passed over: it would have come first
            assert all(put_order[f.payload] > order for f in left)
        else:
            clock.now += seconds
            inbox.charge(scene, seconds * 0.9)
        frames = waiting_frames(inbox)
        assert len(inbox) == len(frames) and inbox.queued_bytes == sum(
            len(f.payload) for f in frames
        )
        assert len(frames) <= capacity
    refused = sum(v for k, v in inbox.refused.items() if k == "inbox_full_heavy_scene")
    assert accepted == handled + refused + len(inbox)
