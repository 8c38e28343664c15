"""handmvnet: multi-view 3D hand pose and mesh estimation."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:  # pragma: no cover
    from .network.model import HandMvNet


def build_model(spec: Any) -> HandMvNet:
    """Build a HandMvNet from a preset name, a YAML path, a ModelConfig or a plain dict (random weights
    unless the backbone config asks for pretrained ones)."""
    from .network.model import build_model as _build

    return _build(spec)


def load_model(path: Any, map_location: Any = "cpu") -> HandMvNet:
    """Load a HandMvNet in eval mode from a handmvnet checkpoint or a ``handmvnet train`` Lightning one."""
    from .network.checkpoint import load_model as _load

    return _load(path, map_location=map_location)
