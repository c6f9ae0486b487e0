"""starnetd: StarNet pedestrian trajectory prediction as a Zenoh daemon."""

__version__ = "0.1.0"
