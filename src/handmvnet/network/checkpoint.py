"""handmvnet checkpoints (docs/DEVELOPING.md "Checkpoints").

A handmvnet checkpoint is a ``torch.save``d dict readable with ``torch.load(weights_only=True)``:
``{"format": "handmvnet", "version": 1, "model_config": <plain dict>, "state_dict": {...}, **extra}``.
A Lightning checkpoint written by ``handmvnet train`` holds ``model_config`` in ``hyper_parameters``
and the network under the ``model.`` prefix; :func:`load_model` reads both.
"""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..config import to_dict
from ..errors import InputError

FORMAT = "handmvnet"
VERSION = 1


def save_checkpoint(path: str | Path, model: nn.Module, **extra: Any) -> Path:
    """Write ``model`` (a HandMvNet) with its config to ``path`` atomically (temp file + os.replace).

    ``extra`` entries (plain types / tensors only) are stored beside the standard keys.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # contiguous: a model trained in channels_last (NHWC) memory writes the same file as one in NCHW
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    data = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": to_dict(model.config),
        "state_dict": state,
        **extra,
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(data, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


#: The first bytes of a pre-1.6 ``torch.save`` file: a protocol-2 pickle of torch's magic number.
_LEGACY_MAGIC = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19"


def _not_a_checkpoint(path: Path) -> str | None:
    """Why ``path`` is not a ``torch.save`` file at all (None when it looks like one)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(_LEGACY_MAGIC))
    except OSError as e:
        return f"cannot read checkpoint ({e.strerror})"
    if not head:
        return "empty file, not a PyTorch checkpoint"
    if head.startswith(b"PK"):
        if not zipfile.is_zipfile(path):
            return "truncated or corrupt PyTorch checkpoint (a zip archive without its directory)"
        with zipfile.ZipFile(path) as z:
            if not any(n.endswith("/data.pkl") or n == "data.pkl" for n in z.namelist()):
                return "not a PyTorch checkpoint (a zip archive without data.pkl, e.g. an .npz or .zip)"
        return None
    if head.startswith(_LEGACY_MAGIC):
        return None
    if head[:1] == b"\x80":
        return "not a PyTorch checkpoint (a plain pickle, not written by torch.save)"
    return "not a PyTorch checkpoint (neither a torch.save zip archive nor a legacy torch file)"


def _load_failure(error: Exception) -> str:
    """One complete line for a ``torch.load(weights_only=True)`` failure of a file that is a checkpoint."""
    text = str(error)
    if isinstance(error, pickle.UnpicklingError) or "Weights only load failed" in text:
        found = re.search(r"GLOBAL ([\w.]+)", text) or re.search(r"Unsupported global: ([\w.]+)", text)
        what = (f"it asks for '{found.group(1)}'" if found
                else "it holds objects other than tensors and containers")
        return (f"needs arbitrary unpickling ({what}): refused; handmvnet loads only tensors and plain "
                "containers (torch.load weights_only=True)")
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), type(error).__name__)
    if "zip archive" in first or "PytorchStreamReader" in first:
        return "truncated or corrupt PyTorch checkpoint (its zip archive cannot be read)"
    return f"truncated or corrupt PyTorch checkpoint ({type(error).__name__}: {first.rstrip('.')})"


def read_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, loaded with ``weights_only=True`` (no arbitrary objects unpickled).

    Every failure is one :class:`InputError` line saying what the file is and is not: missing, not a
    PyTorch checkpoint (text, a plain pickle, an .npz), truncated, needing arbitrary unpickling.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not a checkpoint file", path)
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    why = _not_a_checkpoint(path)
    if why is not None:
        raise InputError(why, path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's pickle-protocol notes; the failure says it all
            data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure means an unusable file for the user
        raise InputError(_load_failure(e), path) from None
    if not isinstance(data, dict):
        raise InputError(f"a PyTorch file holding a {type(data).__name__}, not a checkpoint dict", path)
    return data


def split_checkpoint(data: dict[str, Any], path: str | Path | None = None) -> tuple[dict, dict]:
    """(model_config dict, network state dict) of a handmvnet or Lightning checkpoint dict."""
    if data.get("format") == FORMAT:
        if data.get("version") != VERSION:
            raise InputError(f"unsupported handmvnet checkpoint version {data.get('version')!r}", path)
        return data["model_config"], data["state_dict"]
    hp = data.get("hyper_parameters")
    if (
        isinstance(hp, dict)
        and isinstance(hp.get("model_config"), dict)
        and isinstance(data.get("state_dict"), dict)
    ):
        sd = {k[len("model.") :]: v for k, v in data["state_dict"].items() if k.startswith("model.")}
        if not sd:
            raise InputError("Lightning checkpoint has no 'model.' tensors in its state_dict", path)
        return hp["model_config"], sd
    if isinstance(hp, dict) and "model_params" in hp:
        raise InputError(
            "this is a reference-code checkpoint; convert it with 'handmvnet convert-reference'", path
        )
    raise InputError(
        "not a handmvnet checkpoint (no 'format': 'handmvnet' and no hyper_parameters.model_config)", path
    )


def load_model(path: str | Path, map_location: Any = "cpu") -> nn.Module:
    """A HandMvNet rebuilt from the checkpoint's config, weights loaded (strict), in eval mode."""
    from ..config import from_dict
    from .config import ModelConfig
    from .model import HandMvNet

    data = read_checkpoint(path, map_location)
    cfg_dict, sd = split_checkpoint(data, path)
    if isinstance(cfg_dict, dict) and cfg_dict.get("kind") == "keypoint_fusion":  # network/keypoint_fusion.py
        from .keypoint_fusion import KeypointFusionConfig, KeypointFusionNet

        model = KeypointFusionNet(from_dict(KeypointFusionConfig, cfg_dict, source=path))
    else:
        model = HandMvNet(from_dict(ModelConfig, cfg_dict, source=path))
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    if missing or unexpected:
        what = f"missing '{missing[0]}'" if missing else f"unexpected '{unexpected[0]}'"
        raise InputError(
            f"checkpoint state dict does not fit its model config ({len(missing)} missing, "
            f"{len(unexpected)} unexpected; {what})",
            path,
        )
    bad = [k for k in own if tuple(own[k].shape) != tuple(sd[k].shape)]
    if bad:
        raise InputError(
            f"tensor '{bad[0]}' has shape {tuple(sd[bad[0]].shape)}, expected {tuple(own[bad[0]].shape)}",
            path,
        )
    model.load_state_dict(sd, strict=True)
    return model.to(map_location if isinstance(map_location, (str, torch.device)) else "cpu").eval()
