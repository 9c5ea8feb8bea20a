"""``python -m model.bench``: speed, memory and accuracy of the quality modes in one run (see model.bench.run)."""
