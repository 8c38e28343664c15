r"""Export a trained network (and, separately, the mesh stage) to ONNX for runtimes outside PyTorch.

Symbols: B batch, V views, J = 21 joints, S crop side, h heatmap side, N mesh vertices.

**The network graph** (``export_onnx``) takes the crops the package makes (:func:`handmvnet.codec.make_crops`:
the model's box rule, crop size and normalisation, all recorded in the ``.onnx`` metadata) and returns:

=============  ===========================  =================================================================
name           shape                        meaning
=============  ===========================  =================================================================
``images``     (B, V, 3, S, S) float32      input: normalised crops, view 0 first (the reference view)
``boxes``      (B, V, 4) float32            input: each crop's box, xyxy full-image px
``intrinsics`` (B, V, 3, 3) float32         input (camera models only): full-image K
``joints``     (B, J, 3) float32            root-relative 3D joints, metres, the reference camera's frame
``joints_2d``  (B, V, J, 2) float32         2D joints in crop px (image px = box origin + crop px · side / S)
``heatmaps``   (B, V, J, h, h) float32      heatmap logits
=============  ===========================  =================================================================

``B`` is always dynamic; ``V`` is fixed by ``views`` or, with ``dynamic_views``, any count from 2 to the
model's ``num_views``. There is no ``view_mask`` input (a data-dependent check the exported graph
cannot hold): a missing view is left out of the input, which a dynamic-views graph accepts and which
gives the network's masked result (positional encodings number the present views as the mask does;
tested). Placing the hand in the world (on its joints triangulated with distortion) stays in Python
(:func:`handmvnet.predictor.place_in_world`): it is a few dozen flops of linear algebra per frame.

**The mesh graph** (``export_mesh_onnx``, a separate file): ``joints`` (B, J, 3) metres → ``vertices``
(B, N, 3), the package's IK + skinning (:class:`handmvnet.network.optimize.MeshStage`) for the open
template or MANO, NaN rows where an input row is not finite.

Outputs match PyTorch in fp32 within :data:`ONNX_ATOL` (tested with onnxruntime on the CPU).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .errors import InputError

#: Largest |ONNX − PyTorch| accepted in fp32 (metres for joints and vertices, crop px for 2D, logits):
#: the same math, reordered by the exporter's fusions and onnxruntime's kernels (measured on random
#: networks: about 3e-7 m, 8e-6 px, 2e-7; the mesh 5e-8 m).
ONNX_ATOL = {"joints": 1e-5, "joints_2d": 1e-3, "heatmaps": 1e-4, "vertices": 1e-5}


class _NetworkGraph(nn.Module):
    """The network with plain tensor inputs and outputs (what the exporter traces)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, images: Tensor, boxes: Tensor, intrinsics: Tensor | None = None):
        out = self.net(images, boxes, intrinsics)
        return out.joints, out.joints_2d, out.heatmaps


def _require_onnx() -> None:
    missing = [m for m in ("onnx", "onnxscript") if __import__("importlib").util.find_spec(m) is None]
    if missing:
        raise InputError(f"ONNX export needs {' and '.join(missing)}: pip install 'handmvnet[onnx]'")


def export_onnx(model: nn.Module, path: str | Path, views: int | None = None, dynamic_views: bool = False,
                opset: int = 18) -> Path:
    """Write ``model`` (a HandMvNet network, eval mode) as an ONNX graph (see the module docstring).

    ``views``: the view count of the graph (default: the model's ``num_views``); with ``dynamic_views``
    it is only the example the exporter traces with.
    """
    _require_onnx()
    from .network.flops import example_inputs

    cfg = model.config
    views = int(views or cfg.num_views)
    if not 2 <= views <= cfg.num_views:
        raise InputError(f"--views must be 2..{cfg.num_views} for this model, got {views}")
    net = model.eval().float()
    inputs = example_inputs(net, views, batch=2)
    names = ["images", "boxes"] + (["intrinsics"] if cfg.use_camera else [])
    args = tuple(inputs[n] for n in names)
    batch = torch.export.Dim("batch", min=1, max=4096)
    view = torch.export.Dim("views", min=2, max=int(cfg.num_views)) if dynamic_views else views
    shapes = {"images": {0: batch, 1: view}, "boxes": {0: batch, 1: view}}
    if cfg.use_camera:
        shapes["intrinsics"] = {0: batch, 1: view}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        program = torch.onnx.export(_NetworkGraph(net), args, dynamo=True, input_names=names,
                                    output_names=["joints", "joints_2d", "heatmaps"], opset_version=opset,
                                    dynamic_shapes={"images": shapes["images"], "boxes": shapes["boxes"],
                                                    "intrinsics": shapes.get("intrinsics")},
                                    external_data=False)
    spec = net.input_spec
    _save(program, path, {
        "handmvnet_graph": "network", "views": "dynamic" if dynamic_views else str(views),
        "max_views": str(cfg.num_views), "crop_size": str(spec.crop_size),
        "heatmap_size": str(spec.heatmap_size),
        "box_rule": spec.box_rule, "box_scale": str(spec.box_scale), "normalization": spec.normalization,
        "reference_view": str(cfg.reference_view), "use_camera": str(bool(cfg.use_camera)),
        "model_config": json.dumps(_plain(cfg)),
    })
    return path


def export_mesh_onnx(hand_model: nn.Module, path: str | Path, opset: int = 18) -> Path:
    """Write the mesh stage (joints (B, J, 3) m → vertices (B, N, 3)) of ``hand_model`` as ONNX."""
    _require_onnx()
    from .network.optimize import MeshStage

    stage = MeshStage(hand_model).eval()
    example = hand_model.rest_joints[None].float().repeat(2, 1, 1)
    batch = torch.export.Dim("batch", min=1, max=4096)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        program = torch.onnx.export(stage, (example,), dynamo=True, input_names=["joints"],
                                    output_names=["vertices"], opset_version=opset,
                                    dynamic_shapes={"joints": {0: batch}}, external_data=False)
    _save(program, path, {"handmvnet_graph": "mesh", "hand_model": type(hand_model).__name__,
                          "side": str(getattr(hand_model, "side", "")),
                          "vertices": str(int(hand_model.template_vertices.shape[0]))})
    return path


def _plain(cfg: Any) -> Any:
    from .config import to_dict

    return to_dict(cfg)


def _save(program: Any, path: Path, metadata: dict[str, str]) -> None:
    import onnx

    proto = program.model_proto
    for k, v in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(path))


def onnx_session(path: str | Path):
    """An onnxruntime CPU session of an exported file (InputError when onnxruntime is missing)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise InputError("running an ONNX graph needs onnxruntime: pip install 'handmvnet[onnx]'") from None
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def verify_onnx(model: nn.Module, path: str | Path, views: list[int], batch: int = 2, seed: int = 0
                ) -> dict[str, float]:
    """Run the exported network with onnxruntime on random inputs of each view count in ``views`` and
    return the largest |ONNX − PyTorch| per output (fp32), over all of them."""
    from .network.flops import example_inputs

    sess = onnx_session(path)
    names = [i.name for i in sess.get_inputs()]
    worst = {"joints": 0.0, "joints_2d": 0.0, "heatmaps": 0.0}
    net = model.eval().float()
    for v in views:
        inp = example_inputs(net, v, batch=batch, seed=seed + v)
        got = sess.run(None, {n: inp[n].numpy() for n in names})
        with torch.no_grad():
            want = _NetworkGraph(net)(*(inp[n] for n in names))
        for key, g, w in zip(worst, got, want):
            worst[key] = max(worst[key], float(abs(torch.as_tensor(g) - w).max()))
    return worst


def verify_mesh_onnx(hand_model: nn.Module, path: str | Path, batch: int = 3, seed: int = 0) -> float:
    """Largest |ONNX − :func:`handmvnet.predictor.mesh_of`| (m) of the exported mesh graph on perturbed
    rest skeletons."""
    from .predictor import mesh_of

    g = torch.Generator().manual_seed(seed)
    joints = hand_model.rest_joints[None].float().repeat(batch, 1, 1)
    joints = joints + 0.005 * torch.randn(joints.shape, generator=g)
    got = torch.as_tensor(onnx_session(path).run(None, {"joints": joints.numpy()})[0])
    return float((got - mesh_of(hand_model, joints)).abs().max())
