"""Cameras, rigs, projection, triangulation and crop/heatmap coordinate maps."""
