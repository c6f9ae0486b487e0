"""Wire formats (msgpack detections and predictions, matching schemas/). numpy and msgpack;
no torch, so trackers and robots can import it alone."""
