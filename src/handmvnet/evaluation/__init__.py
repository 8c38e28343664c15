"""Evaluation: predictions of a trained network and the paper's Table 1 row (metrics in handmvnet.metrics)."""
