"""Studies apart from the product: how the shipped stop model and option vote were chosen (research/README.md).
Nothing in app/ or bench/ imports them; run them from the repository root, e.g. `python -m research.stop_study`."""
