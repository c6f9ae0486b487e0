"""StarNet itself: the reference step functions (starnet.py), the fused inference decoder
(fused.py) and checkpoints (checkpoint.py). torch only: no transport, no wire format, no data."""
