"""Inference on per-camera image folders or videos: box tracking, drawing, mesh export and overlays."""
