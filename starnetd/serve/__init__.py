"""The daemon: Zenoh transport (bytes in, bytes out), lifecycle, workers, signals. Never imports
research or tools."""
