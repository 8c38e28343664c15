"""Multi-view hand datasets: one sample schema, adapters for DexYCB-MV, HO3D-MV (original tree and
packed tars), MVHand and the native format, and the crop / heatmap / augmentation transform."""

from .base import MultiViewDataset, select_views
from .registry import FORMATS, build_dataset
from .transforms import Augmentation, MultiViewTransform, collate_multiview

__all__ = [
    "FORMATS", "Augmentation", "MultiViewDataset", "MultiViewTransform", "build_dataset",
    "collate_multiview", "select_views",
]  # fmt: skip
