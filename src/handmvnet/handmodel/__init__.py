"""Hand models (open template, MANO), linear blend skinning and inverse kinematics.

>>> from handmvnet.handmodel import load_hand_model
>>> model = load_hand_model("open")
>>> model.rest_joints.shape
torch.Size([21, 3])
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .base import HandModel, HandOutput, OpenHandModel

__all__ = ["HandModel", "HandOutput", "OpenHandModel", "load_hand_model"]


def load_hand_model(kind: str = "open", mano_dir: str | Path | None = None, side: str = "right") -> HandModel:
    """Build a hand model.

    Args:
        kind: 'open' (the embedded template) or 'mano' (the user's own MANO pickle).
        mano_dir: folder holding ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (or the .pkl file itself);
            required for 'mano'.
        side: 'right' or 'left'.
    """
    if side not in ("right", "left"):
        raise InputError(f"side must be 'right' or 'left', got {side!r}")
    if kind == "open":
        return OpenHandModel(side)
    if kind == "mano":
        if mano_dir is None:
            raise InputError("the MANO model needs mano_dir (the folder with MANO_RIGHT.pkl / MANO_LEFT.pkl)")
        from .mano import ManoModel

        return ManoModel.from_dir(mano_dir, side)
    raise InputError(f"unknown hand model {kind!r} (use 'open' or 'mano')")
