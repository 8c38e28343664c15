"""The one prediction path: eval, infer and the Predictor agree; the checkpoint's input spec decides the
crops; the wrist is triangulated with distortion; the mesh stage; consistent output folders."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from _synthfix import make_synth
from handmvnet.cli import main

FRAMES = 4


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from handmvnet.network.checkpoint import save_checkpoint
    from handmvnet.network.model import build_model

    root = tmp_path_factory.mktemp("pred")
    ds = make_synth(root / "ds", samples=FRAMES, seed=7, rig="mvhand", size="160x120", fractions="0,0,1")
    seq = root / "seq"
    for v in range(4):
        (seq / f"cam{v}").mkdir(parents=True)
        for f in range(FRAMES):
            shutil.copy(ds / "samples" / f"{f:06d}" / f"view_{v}.jpg", seq / f"cam{v}" / f"{f:04d}.jpg")
    torch.manual_seed(0)
    model = build_model("cpu_tiny")
    ckpt = save_checkpoint(root / "model.pt", model)
    return ds, seq, ckpt


def _test_split(ds, spec):
    from handmvnet.data.registry import build_dataset
    from handmvnet.data.transforms import MultiViewTransform

    return build_dataset("native", ds, "test", transform=MultiViewTransform(spec=spec, augment=None))


def test_eval_infer_and_predictor_agree(setup, tmp_path):
    """The same rendered frames through eval's predict, infer (rig + the eval boxes) and the Predictor
    give the same joints (float32 network, same crops: agreement to 1e-5 m / 1e-3 px)."""
    from handmvnet.data.transforms import collate_multiview
    from handmvnet.evaluation.evaluate import predict
    from handmvnet.geometry.camera import CameraRig
    from handmvnet.network.checkpoint import load_model
    from handmvnet.predictor import Predictor

    ds, seq, ckpt = setup
    model = load_model(ckpt)
    data = _test_split(ds, model.input_spec)
    ev = predict(model, data, batch_size=2, progress=False)
    batch = collate_multiview([data[i] for i in range(len(data))])
    boxes = batch["boxes"].numpy()
    np.savez(tmp_path / "boxes.npz", boxes=boxes)
    out = tmp_path / "out"
    assert main(["infer", "--checkpoint", str(ckpt), "--input", str(seq), "--rig", str(ds / "rig.json"),
                 "--boxes", str(tmp_path / "boxes.npz"), "--out", str(out), "--no-pictures", "--no-videos",
                 "--no-meshes", "--quiet"]) == 0
    inf = np.load(out / "predictions.npz")
    rig = CameraRig.from_file(ds / "rig.json")
    pred = Predictor(model, None)
    from handmvnet.data.native import read_sample

    for f in range(FRAMES):
        sample = read_sample(ds, f"{f:06d}")
        p = pred.predict_frames(sample["images"], boxes[f], rig.intrinsics().numpy(),
                                rig.distortion().numpy(), rig.cam_from_world().numpy())
        np.testing.assert_allclose(p.joints_rel[0].numpy(), ev.joints[f], atol=1e-5)
        np.testing.assert_allclose(inf["joints_rel"][f], ev.joints[f], atol=1e-5)
        np.testing.assert_allclose(inf["joints_2d"][f], ev.joints_2d[f], atol=1e-3)
        np.testing.assert_allclose(inf["joints"][f], p.joints[0].numpy(), atol=1e-5)
    # eval's DLT (reference frame, root-relative) equals infer's (world frame) once both are made relative
    world_from_ref = np.linalg.inv(rig.cam_from_world().numpy()[0])
    dlt_world_rel = inf["joints_dlt"] - inf["joints_dlt"][:, :1]
    dlt_ref_rel = dlt_world_rel @ np.linalg.inv(world_from_ref[:3, :3]).T
    np.testing.assert_allclose(dlt_ref_rel, ev.dlt_joints, atol=1e-4)


def test_checkpoint_input_spec_decides_the_crops(setup, tmp_path):
    """Checkpoints with the same weights but another stored input spec crop differently in infer: the
    normalisation changes what the network sees; the box scale is what the tracker uses."""
    from handmvnet.inference.pipeline import InferOptions, InferRun
    from handmvnet.network.checkpoint import load_model, save_checkpoint

    ds, seq, ckpt = setup
    model = load_model(ckpt)
    model.config.input.box_scale = 1.4
    model.config.input.normalization = "none"
    other = save_checkpoint(tmp_path / "other.pt", model)
    boxes = np.tile(np.array([20.0, 0.0, 140.0, 120.0]), (FRAMES, 4, 1))
    np.savez(tmp_path / "b.npz", boxes=boxes)
    res = {}
    for name, c in (("default", ckpt), ("other", other)):
        out = tmp_path / name
        assert main(["infer", "--checkpoint", str(c), "--input", str(seq), "--boxes", str(tmp_path / "b.npz"),
                     "--out", str(out), "--no-pictures", "--no-videos", "--no-meshes", "--quiet"]) == 0
        res[name] = np.load(out / "predictions.npz")["joints_2d"]
    assert np.abs(res["default"] - res["other"]).max() > 1e-2  # different crops, different 2D
    run = InferRun(other, seq, tmp_path / "unused", InferOptions(quiet=True, meshes=False, pictures=False))
    try:
        assert run.tracker.spec.box_scale == pytest.approx(1.4)
        assert run.predictor.spec.normalization == "none"
        joints = np.stack([np.stack([np.linspace(60, 100, 21), np.linspace(40, 80, 21)], -1)] * 4)
        nxt = run.tracker.next_boxes(joints, boxes[0])
        side = nxt[:, 2:3] - nxt[:, 0:1]
        np.testing.assert_allclose(side, 1.4 * 40.0, atol=1e-9)
    finally:
        run.folder.abort()


def test_wrist_triangulated_with_distortion(rng):
    """place_in_world: distorted projections of a known hand give back its wrist and joints (a view
    marked missing, with a wrong 2D, changes nothing)."""
    import cv2

    from handmvnet.predictor import place_in_world

    v = 4
    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    cams = []
    for i in range(v):
        a = 2 * np.pi * i / v
        centre = np.array([0.6 * np.sin(a), 0.05 * i, -0.6 * np.cos(a)])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        r = np.stack([x, np.cross(z, x), z])
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, -r @ centre
        cams.append(m)
    cams = np.stack(cams)
    joints_world = rng.normal(scale=0.04, size=(21, 3)) + [0.02, -0.01, 0.03]
    uv = np.stack([cv2.projectPoints(joints_world, cv2.Rodrigues(c[:3, :3])[0], c[:3, 3], K, dist)[0][:, 0]
                   for c in cams])  # (V, J, 2), an independent projection
    joints_ref = joints_world @ cams[0, :3, :3].T + cams[0, :3, 3]
    rel = torch.as_tensor(joints_ref - joints_ref[:1])[None]
    uv_bad = uv.copy()
    uv_bad[3] += 40.0
    mask = torch.tensor([[True, True, True, False]])

    def t(a):
        return torch.as_tensor(a)[None].expand(1, v, *a.shape)

    root, joints, dlt = place_in_world(rel, torch.as_tensor(uv_bad)[None], mask, t(K), t(dist),
                                       torch.as_tensor(cams)[None])
    # float64 geometry, float32 outputs: 1e-6 m would be exact; 1e-5 m is far below any hand error
    np.testing.assert_allclose(root[0].numpy(), joints_world[0], atol=1e-5)
    np.testing.assert_allclose(joints[0].numpy(), joints_world, atol=1e-5)
    np.testing.assert_allclose(dlt[0].numpy(), joints_world, atol=1e-5)
    # without distortion in the model the same pixels land elsewhere: the distortion is used
    root_nd, _, _ = place_in_world(rel, torch.as_tensor(uv_bad)[None], mask, t(K), None,
                                   torch.as_tensor(cams)[None])
    assert float(np.linalg.norm(root_nd[0].numpy() - joints_world[0])) > 5e-5  # 0.15 mm here, 15x the bound
    # the hand is placed on all its joints: a wrist 25 px off in every view (2.5 cm at this distance)
    # misplaces the triangulated wrist, not the hand
    uv_wrist = uv.copy()
    uv_wrist[:, 0] += 25.0
    root_w, joints_w, dlt_w = place_in_world(rel, torch.as_tensor(uv_wrist)[None], mask, t(K), t(dist),
                                             torch.as_tensor(cams)[None])
    assert float(np.linalg.norm(dlt_w[0, 0].numpy() - joints_world[0])) > 0.02
    np.testing.assert_allclose(joints_w[0].numpy(), joints_world, atol=1e-3)
    # one view: no joint is triangulated, no absolute hand
    one = torch.tensor([[True, False, False, False]])
    assert torch.isnan(place_in_world(rel, torch.as_tensor(uv)[None], one, t(K), t(dist),
                                      torch.as_tensor(cams)[None])[0]).all()


def test_mesh_stage_and_absolute_joints(setup):
    from handmvnet.geometry.camera import CameraRig
    from handmvnet.handmodel import load_hand_model
    from handmvnet.network.checkpoint import load_model
    from handmvnet.predictor import Predictor

    ds, _, ckpt = setup
    from handmvnet.data.native import read_sample

    sample = read_sample(ds, "000000")
    rig = CameraRig.from_file(ds / "rig.json")
    hand = load_hand_model("open")
    pred = Predictor(load_model(ckpt), hand)
    boxes = np.array([[0.0, 0.0, 120.0, 120.0]] * 4)
    p = pred.predict_frames(sample["images"], boxes, rig.intrinsics().numpy(), rig.distortion().numpy(),
                            rig.cam_from_world().numpy())
    assert p.vertices.shape == (1, hand.template_vertices.shape[0], 3) and torch.isfinite(p.vertices).all()
    # the absolute joints are the root-relative ones rotated into the world and placed (root = wrist)
    assert torch.allclose(p.joints[0, 0], p.root[0], atol=1e-6)
    rel = p.joints - p.joints[:, :1]
    assert torch.allclose(rel.norm(dim=-1), p.joints_rel.norm(dim=-1), atol=1e-5)


def test_infer_output_folder_is_consistent(setup, tmp_path, capsys):
    ds, seq, ckpt = setup
    base = ["infer", "--checkpoint", str(ckpt), "--input", str(seq), "--no-meshes", "--no-videos", "--quiet"]
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert main([*base, "--out", str(a_file)]) == 2
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("old")
    assert main([*base, "--out", str(full)]) == 2
    assert sorted(p.name for p in full.iterdir()) == ["keep.txt"]
    # a bad frame: 'stop' leaves nothing (and no staging folder), 'skip' reports it with NaN rows
    bad = tmp_path / "bad"
    shutil.copytree(seq, bad)
    (bad / "cam1" / "0002.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "o"
    assert main([*base, "--input", str(bad), "--out", str(out)]) == 2
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("handmvnet infer: error")]
    assert len(err) == 3 and "0002.jpg" in err[2], err
    assert main([*base, "--input", str(bad), "--out", str(out), "--on-bad-frame", "skip"]) == 0
    p = np.load(out / "predictions.npz")
    assert list(p["frame_ok"]) == [True, True, False, True]
    assert np.isnan(p["joints"][2]).all() and np.isfinite(p["joints"][[0, 1, 3]]).all()
    # --overwrite replaces a finished folder as a whole
    assert main([*base, "--out", str(full), "--overwrite"]) == 0
    assert not (full / "keep.txt").exists() and (full / "predictions.npz").is_file()


def test_infer_left_hand_and_videos(setup, tmp_path):
    import cv2

    ds, seq, ckpt = setup
    out = tmp_path / "left"
    assert main(["infer", "--checkpoint", str(ckpt), "--input", str(seq), "--rig", str(ds / "rig.json"),
                 "--side", "left", "--out", str(out), "--quiet"]) == 0
    p = np.load(out / "predictions.npz")
    assert str(p["side"]) == "left" and np.isfinite(p["vertices"]).all()
    for name in ("cam0", "cam3", "all_views"):
        cap = cv2.VideoCapture(str(out / "videos" / f"{name}.mp4"))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        assert n == FRAMES, name


def test_long_tracked_run_never_grows_past_the_image(setup, tmp_path):
    """200 frames of a hand moving across 160×120 views (a rendered sample translated along a smooth
    path), tracked without a boxes file by an untrained network: every box stays within the image size
    and its centre inside the image, and the fallbacks are reported."""
    import cv2

    ds, _, ckpt = setup
    from handmvnet.data.native import read_sample

    sample = read_sample(ds, "000001")
    seq = tmp_path / "moving"
    frames = 200
    for v, img in enumerate(sample["images"]):
        d = seq / f"cam{v}"
        d.mkdir(parents=True)
        for f in range(frames):
            a = 2 * np.pi * f / frames
            m = np.float32([[1, 0, 30 * np.cos(a + v)], [0, 1, 20 * np.sin(2 * a)]])
            shifted = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]))
            cv2.imwrite(str(d / f"{f:04d}.jpg"), shifted[..., ::-1])
    out = tmp_path / "out"
    assert main(["infer", "--checkpoint", str(ckpt), "--input", str(seq), "--rig", str(ds / "rig.json"),
                 "--out", str(out), "--no-pictures", "--no-videos", "--no-meshes", "--quiet"]) == 0
    boxes = np.load(out / "predictions.npz")["boxes"]
    side = boxes[..., 2] - boxes[..., 0]
    centre = (boxes[..., :2] + boxes[..., 2:]) / 2
    assert boxes.shape == (frames, 4, 4) and (side <= 160 + 1e-3).all() and (side >= 24 - 1e-3).all()
    assert (centre >= -0.5 - 1e-3).all() and (centre <= np.array([159.5, 119.5]) + 1e-3).all()
    import json

    events = json.loads((out / "summary.json").read_text())["tracking"]
    assert sum(events.values()) >= frames * 4 - 4  # every view of every tracked frame is accounted for
