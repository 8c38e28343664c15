"""The synthetic dataset generator: label consistency, masks vs visibility, determinism, resume, CLI."""

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from handmvnet.cli import main
from handmvnet.data.native import list_samples, read_meta, read_sample, read_splits
from handmvnet.errors import InputError
from handmvnet.synth.generate import SynthConfig, generate_dataset

SIZE = (80, 60)
RANDOM = SynthConfig(rig="random", num_views=3, image_size=SIZE, seed=11, image_format="png",
                     occluder_probability=0.7)
PRESET = SynthConfig(rig="mvhand", image_size=SIZE, seed=4, image_format="jpg")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(RANDOM, root / "random", 4, workers=1, progress=False)
    generate_dataset(PRESET, root / "preset", 3, workers=1, progress=False)
    return root


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def assert_same_dataset(a: Path, b: Path) -> None:
    """The same files; text files byte for byte; labels and images up to the rounding of a computation
    run with another thread count (worker processes use 1 thread, this one more): float labels to
    1e-6 relative (float32 is ~6e-8), integer labels exactly, decoded images to a mean of 0.05 grey
    levels (one re-rounded edge pixel), where another pose or scene would differ by tens."""
    fa, fb = files(a), files(b)
    assert fa.keys() == fb.keys()
    for name, data in fa.items():
        if name.endswith(".npz"):
            za, zb = np.load(a / name), np.load(b / name)
            assert sorted(za.files) == sorted(zb.files), name
            for k in za.files:
                x, y = za[k], zb[k]
                assert x.dtype == y.dtype and x.shape == y.shape, (name, k)
                if x.dtype.kind == "f":
                    np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7, err_msg=f"{name}:{k}")
                else:
                    np.testing.assert_array_equal(x, y, err_msg=f"{name}:{k}")
        elif name.endswith((".png", ".jpg")):
            x = cv2.imread(str(a / name), cv2.IMREAD_UNCHANGED).astype(np.int32)
            y = cv2.imread(str(b / name), cv2.IMREAD_UNCHANGED).astype(np.int32)
            assert x.shape == y.shape and np.abs(x - y).mean() < 0.05, name
        else:
            assert data == fb[name], name


def cv_project(points, K, dist, cam_from_world):
    rvec = cv2.Rodrigues(cam_from_world[:3, :3].astype(np.float64))[0]
    tvec = cam_from_world[:3, 3].astype(np.float64)
    uv = cv2.projectPoints(points.astype(np.float64).reshape(-1, 1, 3), rvec, tvec, K.astype(np.float64),
                           dist.astype(np.float64))[0]
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("name", ["random", "preset"])
def test_labels_reproject_through_stored_cameras(datasets, name):
    root = datasets / name
    ids = list_samples(root)
    assert len(ids) == (4 if name == "random" else 3)
    any_distortion = False
    for sid in ids:
        s = read_sample(root, sid)
        for v in range(len(s["images"])):
            uv = cv_project(s["joints_world"], s["intrinsics"][v], s["dist"][v], s["cam_from_world"][v])
            np.testing.assert_allclose(s["joints_2d"][v], uv, atol=1e-3)
            any_distortion |= bool(np.abs(s["dist"][v]).max() > 0)
            assert s["images"][v].shape == (SIZE[1], SIZE[0], 3)
    assert any_distortion  # the check covered distorted cameras


@pytest.mark.parametrize("name", ["random", "preset"])
def test_mask_covers_visible_joints(datasets, name):
    root = datasets / name
    n_vis = n_hidden = 0
    for sid in list_samples(root):
        s = read_sample(root, sid)
        for v, mask in enumerate(s["masks"]):
            assert mask.shape == (SIZE[1], SIZE[0])
            for (u, y), vis in zip(s["joints_2d"][v], s["joints_vis"][v]):
                if not vis:
                    n_hidden += 1
                    continue
                n_vis += 1
                i, j = int(round(y)), int(round(u))
                assert (mask[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2] == 255).any()
            if s["joints_vis"][v].any():
                # the hand is where the joints are: the mask's centroid lies inside the joints' box
                ys, xs = np.nonzero(mask)
                uv = s["joints_2d"][v]
                assert uv[:, 0].min() - 3 <= xs.mean() <= uv[:, 0].max() + 3
                assert uv[:, 1].min() - 3 <= ys.mean() <= uv[:, 1].max() + 3
    assert n_vis > 0 and n_hidden > 0  # both outcomes of the visibility rule occur


def test_reads_back_complete(datasets):
    root = datasets / "preset"
    meta = read_meta(root)
    assert meta["num_views"] == 4 and meta["synth"]["rig"] == "mvhand"
    assert (root / "rig.json").is_file()
    assert not (datasets / "random" / "rig.json").exists()  # random rigs are stored per sample
    splits = read_splits(root)
    assert sorted(sum(splits.values(), [])) == list_samples(root)
    s = read_sample(root, 0)
    assert s["vertices_world"].shape[1] == 3 and s["boxes"].shape == (4, 4)
    bone = np.linalg.norm(s["joints_world"][9] - s["joints_world"][0])
    assert 0.06 < bone < 0.12  # wrist → middle MCP, metres
    assert set(s["joints_vis"].ravel()) <= {0.0, 1.0}


def test_same_seed_same_dataset_any_worker_count(datasets, tmp_path):
    generate_dataset(RANDOM, tmp_path / "again", 4, workers=2, progress=False)
    assert_same_dataset(tmp_path / "again", datasets / "random")
    other = SynthConfig(**{**RANDOM.__dict__, "seed": 12})
    generate_dataset(other, tmp_path / "other", 1, workers=1, progress=False)
    a = np.load(tmp_path / "other" / "samples" / "000000" / "labels.npz")["joints_world"]
    b = np.load(datasets / "random" / "samples" / "000000" / "labels.npz")["joints_world"]
    assert not np.allclose(a, b)


def test_resume_after_interruption(datasets, tmp_path):
    work = tmp_path / "resume"
    shutil.copytree(datasets / "random", work)
    shutil.rmtree(work / "samples" / "000001")  # never written
    half = work / "samples" / ".tmp-000002"  # interrupted while writing
    (work / "samples" / "000002").rename(half)
    (half / "labels.npz").unlink()
    (half / "view_1.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    (work / "splits.json").unlink()
    assert list_samples(work) == ["000000", "000003"]
    result = generate_dataset(RANDOM, work, 4, workers=1, progress=False)
    assert result["generated"] == 2 and result["skipped"] == 2
    assert_same_dataset(work, datasets / "random")
    assert not list((work / "samples").glob(".tmp-*"))
    again = generate_dataset(RANDOM, work, 4, workers=1, progress=False)
    assert again["generated"] == 0


def test_resume_with_other_settings_is_refused(datasets, tmp_path):
    work = tmp_path / "other"
    shutil.copytree(datasets / "preset", work)
    changed = SynthConfig(**{**PRESET.__dict__, "seed": 5})
    with pytest.raises(InputError, match="other synth settings"):
        generate_dataset(changed, work, 3, workers=1, progress=False)


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["synth", "--out", str(out), "--samples", "2", "--rig", "ho3d", "--image-size", "64x48",
            "--quiet", "--seed", "1", "--split-fractions", "0.5,0.5,0"]
    assert main(args) == 0
    assert "2 sample(s) rendered" in capsys.readouterr().out
    assert read_meta(out)["num_views"] == 5
    assert read_splits(out)["test"] == []
    assert main(args) == 0 and "0 sample(s) rendered, 2 already there" in capsys.readouterr().out
    assert main(args[:-2] + ["--seed", "2"]) == 2
    assert "other synth settings" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "x"), "--rig", "nosuch"]) == 2
    assert main(["synth", "--out", str(tmp_path / "x"), "--poses", str(tmp_path / "missing.npz")]) == 2
    assert "missing.npz" in capsys.readouterr().err


def test_given_poses_are_rendered(tmp_path):
    gen_root = tmp_path / "src"
    generate_dataset(SynthConfig(rig="ho3d", image_size=SIZE, seed=2), gen_root, 2, progress=False)
    joints = np.stack([read_sample(gen_root, i)["joints_world"] for i in range(2)])
    joints = joints - joints[:, :1] + np.array([1.0, 2.0, 3.0])  # an arbitrary frame
    np.savez(tmp_path / "poses.npz", joints=joints)
    out = tmp_path / "given"
    assert main(["synth", "--out", str(out), "--poses", str(tmp_path / "poses.npz"), "--rig", "ho3d",
                 "--image-size", "80x60", "--quiet", "--depth"]) == 0
    assert list_samples(out) == ["000000", "000001"]
    for i in range(2):
        s = read_sample(out, i)
        # the depth map is the camera z of the rendered surfaces: near the visible joints, within the
        # visibility tolerance in front of them
        for v in range(5):
            zc = (s["cam_from_world"][v, :3, :3] @ s["joints_world"].T).T[:, 2] + s["cam_from_world"][v, 2, 3]
            for j in np.nonzero(s["joints_vis"][v])[0]:
                x, y = np.round(s["joints_2d"][v, j]).astype(int)
                near = s["depths"][v][max(y - 1, 0):y + 2, max(x - 1, 0):x + 2]
                assert np.nanmax(near) >= zc[j] - 0.026
        s = read_sample(out, i)
        # the articulation is kept (rigidly moved in front of the cameras): same pairwise distances
        d_given = np.linalg.norm(joints[i][:, None] - joints[i][None], axis=-1)
        d_out = np.linalg.norm(s["joints_world"][:, None] - s["joints_world"][None], axis=-1)
        np.testing.assert_allclose(d_out, d_given, atol=1e-5)
        assert s["joints_vis"].sum() > 0


def test_rig_file_with_distortion(tmp_path):
    from handmvnet.synth.rigs import preset_rig

    rig = preset_rig("mvhand").resized((96, 72))
    path = tmp_path / "my_rig.yaml"
    rig.to_camera_rig().to_file(path)
    out = tmp_path / "filerig"
    assert main(["synth", "--out", str(out), "--samples", "2", "--rig", str(path), "--quiet"]) == 0
    s = read_sample(out, 1)
    np.testing.assert_allclose(s["dist"], rig.dist, atol=1e-7)
    # the same rig path with other contents would make the folder inconsistent: refused
    preset_rig("ho3d").resized((96, 72)).to_camera_rig().to_file(path)
    assert main(["synth", "--out", str(out), "--samples", "3", "--rig", str(path), "--quiet"]) == 2
    assert s["images"][0].shape == (72, 96, 3)
    for v in range(4):
        uv = cv_project(s["joints_world"], s["intrinsics"][v], s["dist"][v], s["cam_from_world"][v])
        np.testing.assert_allclose(s["joints_2d"][v], uv, atol=1e-3)


def test_user_backgrounds(tmp_path):
    bg = tmp_path / "bg"
    bg.mkdir()
    for k, colour in enumerate([(0, 0, 255), (0, 255, 0)]):
        cv2.imwrite(str(bg / f"b{k}.png"), np.full((50, 70, 3), colour, np.uint8))
    cfg = SynthConfig(rig="ho3d", image_size=SIZE, seed=1, backgrounds=str(bg), image_format="png",
                      table_probability=0.0)
    generate_dataset(cfg, tmp_path / "ds", 2, progress=False)
    pure = 0
    for i in range(2):
        s = read_sample(tmp_path / "ds", i)
        for img in s["images"]:
            corner = img[:4, :4].reshape(-1, 3).mean(0)
            # a user background shows as a (noisy, white-balanced) pure green or blue corner
            pure += int(corner[0] < 40 and max(corner[1], corner[2]) > 120)
    assert pure > 0
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no .jpg/.png"):
        generate_dataset(SynthConfig(rig="ho3d", backgrounds=str(tmp_path / "empty")), tmp_path / "x", 1,
                         progress=False)


# ------------------------------------------------------------------------------------------------
# rig files: hands go where the cameras look


def _camera_world_rig(path: Path) -> Path:
    """8 DexYCB-like cameras stored as calibration tools (and DexYCB) store them: camera 0 is the world."""
    from handmvnet.synth.rigs import SynthRig, preset_rig

    rig = preset_rig("dexycb")
    cam0_from_world = rig.cam_from_world[0]
    cam_from_cam0 = rig.cam_from_world @ np.linalg.inv(cam0_from_world)
    SynthRig(rig.names, rig.intrinsics, rig.dist, cam_from_cam0, rig.image_size).to_camera_rig().to_file(path)
    return path


def _whole_hand_views(root: Path) -> np.ndarray:
    """Per sample, the views whose 21 labelled joints are all in front of the camera and inside the image."""
    from handmvnet.data.native_adapter import labelled_inside

    return np.array([int(labelled_inside(read_sample(root, sid, decode=False)).all(-1).sum())
                     for sid in list_samples(root)])


def test_rig_whose_world_is_a_camera_gets_hands_in_most_views(tmp_path, capsys):
    from handmvnet.geometry import CameraRig

    rig = _camera_world_rig(tmp_path / "cam0_world.json")
    out = tmp_path / "placed"
    assert main(["synth", "--out", str(out), "--rig", str(rig), "--samples", "30", "--image-size", "160x120",
                 "--quiet", "--seed", "3"]) == 0
    captured = capsys.readouterr()
    assert "whole hand in view:" in captured.out and "warning" not in captured.err
    views = _whole_hand_views(out)
    assert len(views) == 30
    assert np.mean(views >= 6) >= 0.9, views
    # the labels are in the rig's own world frame: they reproject through the stored rig file
    stored = CameraRig.from_file(out / "rig.json")
    s = read_sample(out, 0, decode=False)
    import torch

    uv = stored.project(torch.from_numpy(s["joints_world"].astype(np.float64))).numpy()
    np.testing.assert_allclose(s["joints_2d"], uv, atol=1e-3)

    # the old fixed placement (15 cm in front of the world origin, here camera 0's lens) misses most views:
    # synth and datasets check both say so
    missed = tmp_path / "missed"
    assert main(["synth", "--out", str(missed), "--rig", str(rig), "--samples", "8", "--image-size",
                 "160x120", "--quiet", "--target", "0,0,0.15", "--spread", "0.04",
                 "--split-fractions", "1,0,0"]) == 0
    captured = capsys.readouterr()
    assert "warning: most views do not see the whole hand" in captured.err
    assert np.mean(_whole_hand_views(missed) >= 6) < 0.5
    assert main(["datasets", "check", str(missed), "--format", "native", "--quiet"]) == 0
    report = capsys.readouterr().out
    assert "warning: train: most views do not see the whole hand" in report
    assert "no problems found (1 warning)" in report


def test_axes_meeting_point_and_placement_frame():
    from handmvnet.synth.rigs import TARGET, SynthRig, axes_meeting_point, preset_rig, rig_placement

    rig = preset_rig("dexycb")
    np.testing.assert_allclose(axes_meeting_point(rig), TARGET, atol=1e-9)  # every camera looks at TARGET
    cam0_from_world = rig.cam_from_world[0]
    moved = SynthRig(rig.names, rig.intrinsics, rig.dist, rig.cam_from_world @ np.linalg.inv(cam0_from_world),
                     rig.image_size)
    place = rig_placement(moved)
    np.testing.assert_allclose(place.target, cam0_from_world[:3, :3] @ TARGET + cam0_from_world[:3, 3],
                               atol=1e-9)
    np.testing.assert_allclose(place.to_world(TARGET[None])[0], place.target, atol=1e-12)
    # the scene's up is the rig's up (world z of the preset, seen from camera 0) to within the rolls
    up = cam0_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert float(place.world_from_scene[:3, 2] @ up) > np.cos(np.deg2rad(5))
    assert 0.005 <= place.spread <= 0.06
    # parallel axes never meet: the hand goes on the mean axis, in front of the cameras
    flat = SynthRig(rig.names[:2], rig.intrinsics[:2], rig.dist[:2], np.stack([np.eye(4), np.eye(4)]),
                    rig.image_size[:2])
    flat.cam_from_world[1, 0, 3] = -0.1
    assert axes_meeting_point(flat) is None
    assert rig_placement(flat).target[2] > 0.2


def test_synth_bad_outputs_and_placements(tmp_path, capsys):
    target = tmp_path / "taken.txt"
    target.write_text("not a dataset\n")
    assert main(["synth", "--out", str(target), "--samples", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"handmvnet synth: error: {target}: exists and is not a folder: --out names the dataset "
                   "folder (new, or one to resume)"]
    assert target.read_text() == "not a dataset\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.txt"]
    assert main(["synth", "--out", str(tmp_path / "r"), "--samples", "1", "--rig", "random",
                 "--target", "0,0,0.5", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["handmvnet synth: error: --target needs a fixed rig (a preset or a rig file), "
                   "not 'random'"]
    assert not (tmp_path / "r").exists()
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(tmp_path / "r"), "--samples", "1", "--target", "0,0"])
    assert e.value.code == 2 and "expected X,Y,Z in metres" in capsys.readouterr().err


def test_joint_visibility_rule():
    from handmvnet.synth.generate import joint_visibility
    from handmvnet.synth.renderer import HAND_ID, OCCLUDER_ID

    h, w = 20, 30
    ids = np.zeros((h, w), np.uint8)
    depth = np.full((h, w), np.inf, np.float32)
    ids[:, :10], depth[:, :10] = HAND_ID, 0.50  # hand surface at 0.5 m on the left third
    ids[:, 20:], depth[:, 20:] = OCCLUDER_ID, 0.40  # an object in front on the right third
    ids[0:3, 25:], depth[0:3, 25:] = HAND_ID, 0.50  # hand pixels at the top right corner
    tol = np.full(21, 0.015)
    uv = np.full((21, 2), 15.0)
    z = np.full(21, 0.51)
    uv[0], z[0] = (5.0, 10.0), 0.51  # on the hand, 1 cm behind its surface: visible
    uv[1], z[1] = (5.0, 10.0), 0.60  # on the hand pixels but 10 cm behind them (far side): hidden
    uv[2], z[2] = (24.0, 10.0), 0.50  # behind the object: hidden
    uv[3], z[3] = (10.4, 10.0), 0.51  # rounds to column 10, its window reaches the hand at column 9
    uv[4], z[4] = (11.6, 10.0), 0.51  # rounds to 12: the window (11–13) misses the hand
    uv[5], z[5] = (29.4, 0.0), 0.50  # the top right corner: the window is cut at the border
    uv[6], z[6] = (-3.0, 10.0), 0.51  # outside the image
    uv[7], z[7] = (5.0, 10.0), 0.01  # nearer than the camera's near limit
    uv[8], z[8] = (9.5, 5.0), 0.51  # a half pixel rounds to even (10): still next to column 9
    vis = joint_visibility(uv, z, ids, depth, tol)
    assert vis[:9].tolist() == [True, False, False, True, False, True, False, False, True]
    assert not vis[9:].any()  # the middle of the image: background


@pytest.mark.parametrize("style", ["classic", "realistic"])
def test_object_masks_are_the_objects_beside_the_hand(tmp_path, style):
    """objects_<v>.png: the visible pixels of the held (realistic) or floating (classic) objects, never the
    hand's, and touching it in the views where an object is seen."""
    cfg = SynthConfig(rig="mvhand", image_size=(160, 120), seed=5, image_format="png", style=style,
                      occluder_probability=1.0, table_probability=0.0)
    root = tmp_path / style
    generate_dataset(cfg, root, 3, workers=1, progress=False)
    seen = touching = 0
    for sid in list_samples(root):
        s = read_sample(root, sid)
        assert len(s["object_masks"]) == len(s["masks"]) == 4
        for hand, obj in zip(s["masks"], s["object_masks"]):
            assert obj.shape == hand.shape and set(np.unique(obj)) <= {0, 255}
            assert not ((hand > 0) & (obj > 0)).any()  # a pixel is the hand's or an object's
            if (obj > 0).sum() >= 20:
                seen += 1
                near = cv2.dilate((hand > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                touching += int((near & (obj > 0)).any())
    assert seen >= 3 and touching >= 0.6 * seen, (seen, touching)
    generate_dataset(SynthConfig(rig="mvhand", image_size=(80, 60), seed=5, store_masks=False),
                     tmp_path / "bare", 1, workers=1, progress=False)
    bare = tmp_path / "bare" / "samples"
    assert list(bare.glob("*/view_*")) and not list(bare.glob("*/mask_*")) + list(bare.glob("*/objects_*"))
