"""``handmvnet baseline``: coverage, the common subset, prediction files that ``handmvnet metrics`` reads,
with detections given as a file (a fake detector: ground-truth 2D + noise + dropped views) and with a
small untrained network; no MediaPipe needed."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from _synthfix import make_synth
from handmvnet.cli import main

N = 8


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from handmvnet.data.registry import build_dataset
    from handmvnet.network.checkpoint import save_checkpoint
    from handmvnet.network.model import build_model

    root = tmp_path_factory.mktemp("baseline")
    ds_root = make_synth(root / "ds", samples=N, views=3, seed=11, rig="random", size="320x240",
                         fractions="0,0,1")
    ds = build_dataset("native", ds_root, "test")
    rng = np.random.default_rng(0)
    keys, pts, conf = [], [], []
    for i in range(len(ds)):
        s = ds.get_raw(i)
        keys.append(s["key"])
        p = s["joints_2d"].astype(np.float64) + rng.normal(0, 0.5, s["joints_2d"].shape)
        c = np.ones((3, 21))
        if i == 0:  # found in one view only: not covered
            p[1:], c[1:] = np.nan, 0
        if i == 1:  # two views left: still covered
            p[2], c[2] = np.nan, 0
        pts.append(p)
        conf.append(c)
    det = root / "detections.npz"
    sides = np.where(np.isfinite(np.stack(pts)[..., 0, 0]), "right", "")
    np.savez(det, keys=np.array(keys), joints_2d=np.stack(pts).astype(np.float32),
             confidence=np.stack(conf).astype(np.float32), side=sides,
             side_score=np.where(sides == "right", 0.9, np.nan).astype(np.float32))
    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "model.pt", build_model("cpu_tiny"))
    return ds_root, det, ckpt


def test_mediapipe_rows_from_a_detections_file(setup, tmp_path, capsys):
    ds, det, _ = setup
    out = tmp_path / "out"
    assert main(["baseline", "mediapipe-dlt", "--data", str(ds), "--detections", str(det), "--out", str(out),
                 "--quiet"]) == 0
    text = capsys.readouterr().out
    assert f"{N - 1}/{N} (88 %)" in text and "| common (7) |" in text
    info = json.loads((out / "baseline.json").read_text())["results"]
    assert info["num_samples"] == N and info["num_common"] == N - 1
    for name in ("mediapipe_dlt", "mediapipe_ransac"):
        m = info["methods"][name]
        assert m["covered"] == N - 1
        # 0.5 px noise on 320 x 240 renders: a few millimetres at most
        assert m["all"]["mpjpe_mm"] < 10.0 and m["all"]["pa_mpjpe_mm"] < 10.0
        assert "mpvpe_rel_mm" in m["all"]  # the open template's IK mesh against the dataset's vertices
        pred = np.load(out / f"{name}.npz")
        assert pred["joints"].shape == (N - 1, 21, 3) and pred["num_views"][0].tolist() == [2] * 21
        assert main(["metrics", "--pred", str(out / f"{name}.npz"), "--gt", str(out / f"{name}_gt.npz"),
                     "--json", str(tmp_path / f"{name}.json")]) == 0
        again = json.loads((tmp_path / f"{name}.json").read_text())
        # the files hold float32 copies of the float64 predictions
        assert again["mpjpe_mm"] == pytest.approx(m["all"]["mpjpe_mm"], abs=1e-3)
        assert again["pa_mpvpe_mm"] == pytest.approx(m["all"]["pa_mpvpe_mm"], abs=1e-3)
    gt = np.load(out / "gt.npz")
    assert gt["joints"].shape == (N, 21, 3) and len(gt["keys"]) == N


def test_network_rows_and_its_dlt(setup, tmp_path, capsys):
    ds, det, ckpt = setup
    out = tmp_path / "net"
    assert main(["baseline", "dlt", "--checkpoint", str(ckpt), "--data", str(ds), "--out", str(out),
                 "--no-vertices", "--quiet", "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "| HandMvNet |" in text and "DLT of HandMvNet's 2D" in text and f"{N}/{N} (100 %)" in text
    info = json.loads((out / "baseline.json").read_text())["results"]
    assert info["methods"]["handmvnet"]["covered"] == N
    pred = np.load(out / "handmvnet.npz")
    dlt = np.load(out / "handmvnet_dlt.npz")
    # HandMvNet's joints are its root-relative hand moved onto the DLT of its own 2D joints: never
    # further from those, on the whole, than with the wrist put on its own triangulated point
    d_all = np.linalg.norm(pred["joints"] - dlt["joints"], axis=-1).mean()
    wrist_put = pred["joints"] - pred["joints"][:, :1] + dlt["joints"][:, :1]
    assert d_all <= np.linalg.norm(wrist_put - dlt["joints"], axis=-1).mean() + 1e-6


def test_network_row_is_placed_on_all_its_joints_not_the_wrist(setup):
    """A network whose 2D wrist is 25 px off in every view, its other joints exact: the wrist's DLT
    is centimetres off, the placed hand (all joints' DLT, one trimming step) within a millimetre."""
    from handmvnet.commands.baseline import _add_network_methods, _Samples
    from handmvnet.data.registry import build_dataset

    ds_root, _, _ = setup
    samples = _Samples(build_dataset("native", ds_root, "test"), N, False)
    j2d = [p.copy() for p in samples.joints_2d]
    for p in j2d:
        p[:, 0] += 25.0
    net = {"joints_rel": samples.joints - samples.joints[:, :1], "joints_2d": j2d}
    methods: dict = {}
    _add_network_methods(methods, net, samples, threshold=15.0)
    wrist_err = np.linalg.norm(methods["handmvnet_dlt"]["joints"][:, 0] - samples.joints[:, 0], axis=-1)
    placed_err = np.linalg.norm(methods["handmvnet"]["joints"] - samples.joints, axis=-1).mean(-1)
    assert wrist_err.min() > 0.01
    assert placed_err.max() < 1e-3


def test_all_rows_in_one_table(setup, tmp_path, capsys):
    ds, det, ckpt = setup
    assert main(["baseline", "mediapipe-dlt", "--data", str(ds), "--detections", str(det), "--checkpoint",
                 str(ckpt), "--triangulation", "ransac", "--no-vertices", "--quiet", "--limit", "4"]) == 0
    text = capsys.readouterr().out
    rows = [line for line in text.splitlines() if line.startswith("| all") or line.startswith("| common")]
    assert len(rows) == 6 and "| common (3) |" in text and "3/4 (75 %)" in text


@pytest.mark.parametrize("argv,message", [
    (["--triangulation", "svd"], "--triangulation must be dlt, ransac"),
    (["--threshold", "0"], "--threshold must be positive"),
    (["--views", "0"], "--views needs at least 2 views"),
])
def test_bad_options_are_one_line_errors(setup, capsys, argv, message):
    ds, det, _ = setup
    assert main(["baseline", "mediapipe-dlt", "--data", str(ds), "--detections", str(det), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_detections_of_another_split_are_refused(setup, tmp_path, capsys):
    ds, det, _ = setup
    d = dict(np.load(det))
    d["keys"] = d["keys"][::-1]
    np.savez(tmp_path / "other.npz", **d)
    assert main(["baseline", "mediapipe-dlt", "--data", str(ds), "--detections",
                 str(tmp_path / "other.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert "other.npz: its samples are not those of this split" in err
    missing = str(tmp_path / "none")
    assert main(["baseline", "mediapipe-dlt", "--data", missing, "--detections", str(det)]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
