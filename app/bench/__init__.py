"""`sevln bench`: the benchmark harness (HTTP robot, in-process runner, reports, plots, performance figures)."""
