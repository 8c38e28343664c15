"""The HandMvNet network: backbone, 2D head + soft-argmax, point sampler, encodings, attention fusion,
graph-convolution decoder and absolute root (PAPER §2), assembled from a typed :class:`ModelConfig`."""

from .config import ModelConfig, list_presets, model_config_from

__all__ = ["ModelConfig", "list_presets", "model_config_from"]
