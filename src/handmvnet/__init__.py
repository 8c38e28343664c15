"""handmvnet: multi-view 3D hand pose and mesh estimation."""

__version__ = "0.1.0"
