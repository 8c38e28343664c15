"""``handmvnet infer``: a trained network over synchronised multi-camera frames.

Per frame: crop every view with its box, run the network, turn the 2D joints back into image pixels,
fit the hand model to the 3D joints, and (with a rig) place the hand in the rig's world frame.

Crop boxes (xyxy, full-image px), in order of preference:

1. a boxes file (``.npz`` with ``boxes`` (F, V, 4) for all F frames and V selected views);
2. tracking: the box of frame f + 1 is the square box around frame f's predicted 2D joints, side
   ``box_scale`` (2, the training convention) × their larger extent;
3. the first frame without a boxes file: a centred square of the image's shorter side, refined by
   ``first_frame_refine`` extra passes that re-crop around the prediction (the hand should be near the
   image centre and fill a good part of it for this start to work; otherwise give a boxes file).

Cameras: a rig file gives intrinsics, distortion and extrinsics (its camera count must match the input's
views). Without one, each view gets a pinhole K with focal length = the image's larger side and the
principal point at the centre; the 3D output then stays root-relative in view 0's frame.

Absolute 3D (with a rig): the predicted 2D wrist of every view is triangulated (DLT, with distortion)
into the rig's world frame and the root-relative joints (view-0 frame) are rotated into the world frame
and placed there. Without a rig, view 0's overlay places the hand by a least-squares translation that
makes its projected joints meet the predicted 2D joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..errors import InputError
from .readers import MultiViewSource


@dataclass
class Cameras:
    """Per-view cameras of the input: K (V, 3, 3), dist (V, 5), cam_from_world (V, 4, 4) or None."""

    K: np.ndarray
    dist: np.ndarray
    cam_from_world: np.ndarray | None
    rig: Any = None


def default_intrinsics(image_sizes: np.ndarray) -> np.ndarray:
    """(V, 3, 3) pinhole guesses for images (V, 2) [W, H]: f = max(W, H), centre principal point."""
    K = np.zeros((len(image_sizes), 3, 3))
    for v, (w, h) in enumerate(image_sizes):
        K[v] = [[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]]
    return K


def load_cameras(source: MultiViewSource, rig_path: str | Path | None) -> Cameras:
    """Cameras from a rig file (checked against the input's view count) or default pinhole guesses."""
    if rig_path is None:
        return Cameras(default_intrinsics(source.image_sizes), np.zeros((source.num_views, 5)), None)
    from ..geometry.camera import CameraRig

    rig = CameraRig.from_file(rig_path)
    if len(rig) != source.num_views:
        names = set(rig.names)
        if set(source.names) <= names:
            rig = rig.subset(list(source.names))
        else:
            raise InputError(f"rig has {len(rig)} cameras but the input has {source.num_views} views "
                             f"({', '.join(source.names)})", rig_path)
    K = rig.intrinsics().numpy()
    dist = rig.distortion().numpy()
    return Cameras(K, dist if dist.shape == (len(rig), 5) else np.zeros((len(rig), 5)),
                   rig.cam_from_world().numpy(), rig)


def load_boxes(path: str | Path, num_frames: int, num_views: int) -> np.ndarray:
    """Boxes (F, V, 4) xyxy px from an ``.npz`` with ``boxes``; shape and finiteness checked."""
    from ..io import check_points, load_npz

    boxes = check_points(load_npz(path, ["boxes"])["boxes"], "boxes", path, (num_frames, num_views, 4))
    if ((boxes[..., 2] <= boxes[..., 0]) | (boxes[..., 3] <= boxes[..., 1])).any():
        raise InputError("'boxes' has an empty box (need x1 > x0 and y1 > y0)", path)
    return boxes


def centre_boxes(image_sizes: np.ndarray) -> np.ndarray:
    """(V, 4) centred squares of each image's shorter side."""
    out = []
    for w, h in image_sizes:
        s = min(w, h)
        cx, cy = (w - 1) / 2, (h - 1) / 2
        out.append([cx - s / 2, cy - s / 2, cx + s / 2, cy + s / 2])
    return np.asarray(out, np.float64)


def track_boxes(joints_2d_img: np.ndarray, previous: np.ndarray, scale: float = 2.0,
                min_side: float = 24.0) -> np.ndarray:
    """Next frame's boxes (V, 4) around predicted joints (V, J, 2) image px; a view whose joints are not
    finite keeps its ``previous`` box. Side = ``scale`` × the larger joint extent, at least ``min_side``."""
    out = previous.copy()
    for v, pts in enumerate(joints_2d_img):
        if not np.isfinite(pts).all():
            continue
        lo, hi = pts.min(0), pts.max(0)
        c = (lo + hi) / 2
        half = max((hi - lo).max() * scale, min_side) / 2
        out[v] = [c[0] - half, c[1] - half, c[0] + half, c[1] + half]
    return out


def crop_views(images: list[np.ndarray], boxes: np.ndarray, size: int) -> torch.Tensor:
    """ImageNet-normalised crops (V, 3, S, S) of RGB images by boxes (V, 4), zero padding outside."""
    from ..geometry.crops import crop_from_img_affine

    a = crop_from_img_affine(torch.as_tensor(boxes, dtype=torch.float64), size).numpy()
    mean = np.array([0.485, 0.456, 0.406], np.float32)
    std = np.array([0.229, 0.224, 0.225], np.float32)
    crops = []
    for img, m in zip(images, a):
        c = cv2.warpAffine(img, m[:2], (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        crops.append(((c.astype(np.float32) / 255.0 - mean) / std).transpose(2, 0, 1))
    return torch.from_numpy(np.stack(crops))


def fit_translation(joints_rel: np.ndarray, joints_2d: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Translation t (3,) that makes ``K (joints_rel + t)`` meet the 2D joints (J, 2) best (linear LSQ).

    From u = fx (X + tx) / (Z + tz) + cx: fx tx − (u − cx) tz = (u − cx) Z − fx X, likewise for y.
    """
    X, Y, Z = joints_rel.T
    du, dv = joints_2d[:, 0] - K[0, 2], joints_2d[:, 1] - K[1, 2]
    fx, fy = K[0, 0], K[1, 1]
    zeros = np.zeros_like(X)
    A = np.concatenate([np.stack([np.full_like(X, fx), zeros, -du], 1),
                        np.stack([zeros, np.full_like(X, fy), -dv], 1)])
    b = np.concatenate([du * Z - fx * X, dv * Z - fy * Y])
    t, *_ = np.linalg.lstsq(A, b, rcond=None)
    return t


class HandInference:
    """A loaded network + hand model, applied frame by frame (see the module docstring)."""

    def __init__(self, model: torch.nn.Module, hand_model: torch.nn.Module | None, device: torch.device):
        self.model = model.to(device).eval()
        self.hand_model = hand_model
        self.device = device
        self.size = int(model.config.input_size)

    @torch.no_grad()
    def __call__(self, images: list[np.ndarray], boxes: np.ndarray, cams: Cameras) -> dict[str, np.ndarray]:
        from ..geometry.crops import img_from_crop

        crops = crop_views(images, boxes, self.size)[None].to(self.device)
        b = torch.as_tensor(boxes, dtype=torch.float32)[None].to(self.device)
        K = torch.as_tensor(cams.K, dtype=torch.float32)[None].to(self.device)
        out = self.model(crops, b, intrinsics=K if self.model.config.use_camera else None)
        joints_rel = (out.joints - out.joints[:, :1])[0].double().cpu().numpy()  # (J, 3) view-0 frame
        j2d = img_from_crop(out.joints_2d.float(), b, self.size)[0].double().cpu().numpy()  # (V, J, 2)
        res = {"joints_rel": joints_rel, "joints_2d": j2d}
        if cams.rig is not None:
            wrist = cams.rig.triangulate(torch.as_tensor(j2d[:, :1], dtype=torch.float64))[0].numpy()
            joints_dlt = cams.rig.triangulate(torch.as_tensor(j2d, dtype=torch.float64)).numpy()
            world_from_ref = np.linalg.inv(cams.cam_from_world[0])
            res["joints"] = joints_rel @ world_from_ref[:3, :3].T + wrist
            res["joints_dlt"] = joints_dlt
        return res


def run_inference(checkpoint: str | Path, input: str | Path, out: str | Path, rig: str | Path | None = None,
                  boxes: str | Path | None = None, views: list[int | str] | None = None,
                  mano_dir: str | Path | None = None, device: str = "auto", pictures: bool = True,
                  meshes: bool = True, first_frame_refine: int = 2, box_scale: float = 2.0,
                  progress: bool = True) -> dict[str, Any]:
    """What ``handmvnet infer`` does; returns a summary (frames, views, written paths)."""
    from tqdm import tqdm

    from ..evaluation.evaluate import resolve_device
    from ..network.checkpoint import load_model
    from .readers import open_input

    source = open_input(input, views)
    cams = load_cameras(source, rig)
    box_arr = load_boxes(boxes, source.num_frames, source.num_views) if boxes is not None else None
    model = load_model(checkpoint)
    if source.num_views > model.config.num_views:
        raise InputError(f"the model takes at most {model.config.num_views} views, the input has "
                         f"{source.num_views} (choose some with --views)", input)
    hand_model = None
    if meshes or pictures:
        from ..handmodel import load_hand_model

        hand_model = load_hand_model("mano" if mano_dir else "open", mano_dir=mano_dir)
    engine = HandInference(model, hand_model, resolve_device(device))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frame_names = source.frame_names()
    acc: dict[str, list[np.ndarray]] = {"joints_rel": [], "joints_2d": [], "boxes": [], "joints": [],
                                        "joints_dlt": [], "vertices": []}
    current = centre_boxes(source.image_sizes) if box_arr is None else None
    faces = hand_model.faces.cpu().numpy() if hand_model is not None else None
    for f, images in enumerate(tqdm(source, total=source.num_frames, desc="infer", unit="frame",
                                    disable=not progress)):
        if box_arr is not None:
            frame_boxes = box_arr[f]
        else:
            frame_boxes = current
            if f == 0:
                for _ in range(first_frame_refine):
                    pre = engine(images, frame_boxes, cams)
                    frame_boxes = track_boxes(pre["joints_2d"], frame_boxes, box_scale)
        res = engine(images, frame_boxes, cams)
        if box_arr is None:
            current = track_boxes(res["joints_2d"], frame_boxes, box_scale)
        acc["joints_rel"].append(res["joints_rel"])
        acc["joints_2d"].append(res["joints_2d"])
        acc["boxes"].append(frame_boxes)
        if "joints" in res:
            acc["joints"].append(res["joints"])
            acc["joints_dlt"].append(res["joints_dlt"])
        verts_ref = None
        if hand_model is not None:
            from ..handmodel.ik import joints_to_mesh

            target = res["joints"] if "joints" in res else res["joints_rel"]
            verts = joints_to_mesh(hand_model, torch.as_tensor(target[None], dtype=torch.float32),
                                   check_side=False).vertices[0].double().numpy()
            acc["vertices"].append(verts)
            if meshes:
                export_mesh(verts, faces, out / "meshes" / f"{f:06d}")
            verts_ref = verts
        if pictures:
            write_pictures(out / "pictures", f, source.names, images, res, verts_ref, faces, cams)
    arrays: dict[str, np.ndarray] = {
        "joints_rel": np.stack(acc["joints_rel"]).astype(np.float32),
        "joints_2d": np.stack(acc["joints_2d"]).astype(np.float32),
        "boxes": np.stack(acc["boxes"]).astype(np.float32),
        "camera_names": np.array(source.names), "frame_names": np.array(frame_names),
    }
    if acc["joints"]:
        arrays["joints"] = np.stack(acc["joints"]).astype(np.float32)
        arrays["joints_dlt"] = np.stack(acc["joints_dlt"]).astype(np.float32)
        arrays["frame"] = np.array("world")
    else:
        arrays["joints"] = arrays["joints_rel"]
        arrays["frame"] = np.array("view0_root_relative")
    if acc["vertices"]:
        arrays["vertices"] = np.stack(acc["vertices"]).astype(np.float32)
        arrays["faces"] = faces.astype(np.int32)
    np.savez(out / "predictions.npz", **arrays)
    return {"frames": source.num_frames, "views": source.names, "out": str(out),
            "predictions": str(out / "predictions.npz"), "absolute": bool(acc["joints"])}


def export_mesh(vertices: np.ndarray, faces: np.ndarray, stem: Path) -> None:
    """Write ``stem.obj`` and ``stem.glb`` (trimesh) of one mesh (N, 3) metres, faces (F, 3)."""
    import trimesh

    stem.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.export(str(stem.with_suffix(".obj")))
    mesh.export(str(stem.with_suffix(".glb")))


def write_pictures(folder: Path, frame: int, names: list[str], images: list[np.ndarray],
                   res: dict[str, np.ndarray], vertices: np.ndarray | None, faces: np.ndarray | None,
                   cams: Cameras) -> None:
    """``folder/<camera>/<frame>.jpg``: the mesh rendered over each view and the 2D joints drawn.

    With a rig the mesh (world frame) is drawn in every view; without one only in view 0, placed by
    :func:`fit_translation`.
    """
    from .drawing import draw_skeleton, render_mesh_overlay

    for v, (name, img) in enumerate(zip(names, images)):
        pic = img.copy()
        if vertices is not None and faces is not None:
            if cams.cam_from_world is not None:
                c = cams.cam_from_world[v]
                verts_cam = vertices @ c[:3, :3].T + c[:3, 3]
                render_mesh_overlay(pic, verts_cam, faces, cams.K[v], dist=cams.dist[v])
            elif v == 0:
                t = fit_translation(res["joints_rel"], res["joints_2d"][0], cams.K[0])
                render_mesh_overlay(pic, vertices + t, faces, cams.K[0])  # root-relative + t
        draw_skeleton(pic, res["joints_2d"][v], thickness=max(1, round(min(img.shape[:2]) / 240)))
        d = folder / name
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / f"{frame:06d}.jpg"), pic[..., ::-1])
