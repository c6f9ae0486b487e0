"""The streaming engine: per-scene track table and incremental hub/encoder state, one batched
step per tick (streaming.py), and the counter-based noise it shares with evaluation (noise.py).
Knows StarNet, never Zenoh or msgpack."""
