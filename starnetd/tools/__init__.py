"""What people run beside the daemon: replay/watch/query/status/router, the demo, the simulator,
plots and recordings, the benchmarks."""
