"""The one prediction path shared by eval, infer, the training pictures and the live pipeline:
:class:`Predictor` (views → network → 2D image px → 3D → mesh) and crop-box tracking."""

from .core import (
    Prediction,
    Predictor,
    mesh_of,
    parse_views,
    place_in_world,
    resolve_device,
    root_from_joints,
)
from .tracking import BoxTracker, TrackerSettings, centre_boxes, clamp_box

__all__ = ["BoxTracker", "Prediction", "Predictor", "TrackerSettings", "centre_boxes", "clamp_box",
           "mesh_of", "parse_views", "place_in_world", "resolve_device", "root_from_joints"]
