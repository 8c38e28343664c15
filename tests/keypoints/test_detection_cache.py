"""Detection caches (a detector's detections of rendered samples with their labels) as training batches:
``handmvnet keypoints detect --detections``, :func:`load_detection_cache`, :func:`cache_batch` and the
generator's ``detections`` / ``detections_fraction``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handmvnet.cli import main
from handmvnet.errors import InputError
from handmvnet.geometry.projection import project_points, transform_points
from handmvnet.keypoints.cache import cache_batch, load_detection_cache
from handmvnet.keypoints.data import Detections, read_labels, save_detections
from handmvnet.keypoints.generator import GeneratorConfig, KeypointBatchGenerator


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """10 samples of 4 views (blank images: only labels and cameras are read) whose 'detections' are the
    true projections, with a missed view in every other sample, and the cache written from them."""
    from handmvnet.data.native import NativeWriter

    root = tmp_path_factory.mktemp("cache") / "ds"
    gen = KeypointBatchGenerator(GeneratorConfig(error_model=None, pose_pool=16, rig_pool=4), seed=3)
    b = gen.batch(10, 4)
    true_2d = project_points(
        transform_points(b["cam_from_ref"].double(), b["joints_ref"].double()[:, None]),
        b["intrinsics"].double(),
        b["dist"].double(),
    ).numpy()
    w = NativeWriter(root, None, 4)
    image = np.zeros((480, 640, 3), np.uint8)
    for i in range(10):
        cams = {
            "intrinsics": b["intrinsics"][i].numpy(),
            "dist": b["dist"][i].numpy(),
            "cam_from_world": b["cam_from_ref"][i].numpy(),
            "image_size": b["image_size"][i].numpy().astype(int),
        }
        w.write_sample(
            i, [image] * 4, b["joints_ref"][i].numpy(), true_2d[i], np.ones((4, 21), np.uint8), cameras=cams
        )
    w.write_splits({"train": [], "val": [], "test": list(range(10))})
    keys = [str(k) for k in read_labels(root).keys]
    conf = np.ones((10, 4, 21))
    pts = true_2d.copy()
    pts[::2, 1] = np.nan  # view 1 of samples 0, 2, ... missed
    conf[::2, 1] = 0
    save_detections(root / "detections.npz", Detections(keys, pts, conf, detector="projections"))
    cache = root / "cache.npz"
    rc = main(
        [
            "keypoints",
            "detect",
            "--data",
            str(root),
            "--detections",
            str(root / "detections.npz"),
            "--out",
            str(cache),
        ]
    )
    assert rc == 0
    return root, cache, pts


def test_cache_holds_the_labels_of_its_samples(dataset):
    root, path, pts = dataset
    labels = read_labels(root)
    c = load_detection_cache(path)
    assert c.keys == labels.keys and len(c) == 10 and c.num_views == 4 and c.detector == "projections"
    np.testing.assert_allclose(c.joints_ref, labels.joints_ref, atol=1e-9)
    np.testing.assert_allclose(c.intrinsics, labels.intrinsics, atol=1e-9)
    np.testing.assert_allclose(c.cam_from_ref, labels.cam_from_ref, atol=1e-9)
    np.testing.assert_allclose(c.image_size, labels.image_size)
    np.testing.assert_allclose(c.joints_2d, pts, atol=1e-9)  # NaN where missed, in the same places
    assert not c.found[0, 1] and c.found[1, 1]


@pytest.mark.parametrize("views", [2, 4, 6])
def test_cache_batches_keep_cameras_detections_and_joints_aligned(dataset, views):
    _, path, _ = dataset
    c = load_detection_cache(path)
    b = cache_batch([c], np.random.default_rng(views), 40, views)
    assert b["joints_2d"].shape == (40, views, 21, 2) and b["cam_from_ref"].shape == (40, views, 4, 4)
    # view 0 is the reference of every sample, and the labels are expressed in it
    eye = torch.eye(4).expand(40, 4, 4)
    assert (b["cam_from_ref"][:, 0] - eye).abs().max() < 1e-5
    assert b["joints_rel"][:, 0].abs().max() < 1e-7
    # the detections are the true projections: re-projecting the batch's joints with its cameras must
    # give them back wherever the view has a detection, whichever views were picked in whichever order
    uv = project_points(
        transform_points(b["cam_from_ref"].double(), b["joints_ref"].double()[:, None]),
        b["intrinsics"].double(),
        b["dist"].double(),
    )
    err = (uv - b["joints_2d"].double()).norm(dim=-1)
    seen = torch.isfinite(b["joints_2d"]).all(-1)
    assert seen.any() and err[seen].max() < 0.05  # px (float32 storage)
    assert (b["confidence"][~seen] == 0).all()
    assert torch.equal(b["found"], seen.any(-1))  # booleans
    if views > c.num_views:  # padded views have no detection
        assert seen[:, c.num_views :].sum() == 0 and (b["found"].sum(1) <= c.num_views).all()


def test_generator_mixes_cache_samples_into_its_batches(dataset):
    _, path, _ = dataset
    cfg = GeneratorConfig(
        error_model=None, pose_pool=16, rig_pool=4, detections=[str(path)], detections_fraction=0.25
    )
    b = KeypointBatchGenerator(cfg, seed=0).batch(16, 3)
    assert b["joints_2d"].shape == (16, 3, 21, 2)
    c = load_detection_cache(path)
    # the first 4 samples are cache samples: their root-relative joints are those of some cached hand
    cached = torch.from_numpy(c.joints_ref - c.joints_ref[:, :1]).float()
    lengths = cached.norm(dim=-1)  # rotation-invariant: bone lengths to the wrist
    for i in range(16):
        d = (b["joints_rel"][i].norm(dim=-1)[None] - lengths).abs().amax(-1).min()
        assert (d < 1e-5) == (i < 4), i
    only = GeneratorConfig(
        error_model=None, pose_pool=16, rig_pool=4, detections=[str(path)], detections_fraction=1.0
    )
    b = KeypointBatchGenerator(only, seed=1).batch(8, 5)
    assert b["joints_2d"].shape == (8, 5, 21, 2) and b["valid"].all()


def test_bad_caches_are_one_line_input_errors(dataset, tmp_path, capsys):
    root, path, _ = dataset
    with pytest.raises(InputError, match="no labels.*keypoints detect"):
        load_detection_cache(root / "detections.npz")  # a plain detections file
    good = dict(np.load(path))
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{**good, "intrinsics": good["intrinsics"][:, :3]})
    with pytest.raises(InputError, match="'intrinsics' must be"):
        load_detection_cache(bad)
    cfr = good["cam_from_ref"].copy()
    cfr[:, 0, 0, 3] = 0.5
    np.savez(bad, **{**good, "cam_from_ref": cfr})
    with pytest.raises(InputError, match="view 0 must be the identity"):
        load_detection_cache(bad)
    text = tmp_path / "text.npz"
    text.write_text("not an archive")
    with pytest.raises(InputError, match="not a readable"):
        load_detection_cache(text)
    # a training config naming a bad cache stops at once with one line and exit 2
    cfg = tmp_path / "kp.yaml"
    cfg.write_text(
        "task: keypoint_fusion\nmodel: keypoint_fusion\n"
        f"generator: {{detections: ['{root / 'detections.npz'}']}}\n"
        "trainer: {max_steps: 1}\n"
    )
    capsys.readouterr()
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no labels" in err


def test_mediapipe_config_trains_on_a_cache(dataset, tmp_path, capsys):
    """configs/keypoint_fusion_mediapipe.yaml: without its caches, one line and exit 2; with a cache given,
    a few steps train and the checkpoint fuses (tiny settings)."""
    import handmvnet
    from handmvnet.keypoints.fuse import load_keypoint_fusion

    _, path, _ = dataset
    cfg = str(handmvnet.__path__[0]) + "/configs/keypoint_fusion_mediapipe.yaml"
    capsys.readouterr()
    assert main(["train", "--config", cfg, "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "real8" in err
    small = [
        "trainer.max_time=null",
        "trainer.max_steps=4",
        "steps_per_epoch=2",
        "val_batches=1",
        "val_batch_size=8",
        "val_views=[2]",
        "batch_size=8",
        "num_workers=0",
        "generator.pose_pool=32",
        "generator.rig_pool=4",
        "logging.progress_bar=false",
        "logging.csv=false",
        "model_overrides.width=16",
        "model_overrides.embed_hidden=16",
        "model_overrides.global_hidden=16",
        f"generator.detections=[{path}]",
    ]
    assert main(["train", "--config", cfg, "--out", str(tmp_path / "runs"), "--set", *small]) == 0
    run = next((tmp_path / "runs").iterdir())
    model = load_keypoint_fusion(run / "checkpoints" / "last.pt")
    assert model.config.global_hidden == 16 and model.config.hand_context and model.config.hint_fallback
    assert model.config.use_world
    c = load_detection_cache(path)
    out = model(
        torch.from_numpy(c.joints_2d[:3]).float(),
        torch.from_numpy(c.confidence[:3]).float(),
        torch.from_numpy(c.intrinsics[:3]).float(),
        torch.from_numpy(c.dist[:3]).float(),
        torch.from_numpy(c.cam_from_ref[:3]).float(),
    )
    assert torch.isfinite(out.joints).all()


def _world_cache(root, pts, tmp_path):
    """The fixture's detections with a "detector" 3D hand: the true hand in each camera's frame, shifted
    to an origin of its own, NaN where the view has no detection; written as a cache."""
    labels = read_labels(root)
    cam = np.einsum("nvij,nkj->nvki", labels.cam_from_ref[..., :3, :3], labels.joints_ref)
    cam = cam + labels.cam_from_ref[:, :, None, :3, 3] + 0.3
    world = np.where(np.isfinite(pts).all(-1)[..., None], cam, np.nan)
    det = Detections(labels.keys, pts, np.where(np.isfinite(pts).all(-1), 1.0, 0.0), detector="projections",
                     joints_3d=world)
    save_detections(tmp_path / "d.npz", det)
    path = tmp_path / "cache.npz"
    assert main(["keypoints", "detect", "--data", str(root), "--detections", str(tmp_path / "d.npz"),
                 "--out", str(path)]) == 0
    return path, world


def test_detector_3d_hands_travel_with_their_views(dataset, tmp_path):
    root, _, pts = dataset
    path, world = _world_cache(root, pts, tmp_path)
    c = load_detection_cache(path)
    np.testing.assert_allclose(c.joints_3d, world, atol=1e-6)  # float32 storage; NaN in the same places
    b = cache_batch([c], np.random.default_rng(0), 30, 3)
    # in every batch view, turning the 3D hand back into view 0's frame gives the batch's joints' shape
    rot = b["cam_from_ref"][..., :3, :3].double()
    back = b["joints_3d"].double() @ rot  # row vectors: camera → view 0 axes
    seen = torch.isfinite(b["joints_2d"]).all(-1).all(-1)
    assert torch.equal(torch.isfinite(b["joints_3d"]).all(-1).all(-1), seen)
    rel = back - back[..., :1, :]
    err = (rel - b["joints_rel"].double()[:, None]).norm(dim=-1).amax(-1)
    assert seen.any() and err[seen].max() < 1e-4
    # generated samples have none
    cfg = GeneratorConfig(error_model=None, pose_pool=16, rig_pool=4, detections=[str(path)],
                          detections_fraction=0.5)
    g = KeypointBatchGenerator(cfg, seed=0).batch(8, 3)
    assert torch.isnan(g["joints_3d"][4:]).all() and torch.isfinite(g["joints_3d"][:4]).any()
    # a wrong joints_3d is one line naming it
    good = dict(np.load(path))
    np.savez(tmp_path / "bad.npz", **{**good, "joints_3d": good["joints_3d"][..., :2]})
    with pytest.raises(InputError, match="'joints_3d' must be"):
        load_detection_cache(tmp_path / "bad.npz")


def test_uncalibrated_mediapipe_config_trains_on_world_hands(dataset, tmp_path):
    """configs/keypoint_fusion_wo_cam_mediapipe.yaml: a few steps on a cache with 3D hands, and the
    checkpoint fuses detections without any calibration, using them."""
    import handmvnet
    from handmvnet.keypoints.fuse import fuse_keypoints, load_keypoint_fusion

    root, _, pts = dataset
    path, world = _world_cache(root, pts, tmp_path)
    cfg = str(handmvnet.__path__[0]) + "/configs/keypoint_fusion_wo_cam_mediapipe.yaml"
    small = ["trainer.max_time=null", "trainer.max_steps=4", "steps_per_epoch=2", "val_batches=1",
             "val_batch_size=8", "val_views=[2]", "batch_size=8", "num_workers=0", "generator.pose_pool=32",
             "generator.rig_pool=4", "logging.progress_bar=false", "logging.csv=false",
             "model_overrides.width=16", "model_overrides.embed_hidden=16", f"generator.detections=[{path}]"]
    assert main(["train", "--config", cfg, "--out", str(tmp_path / "runs"), "--set", *small]) == 0
    run = next((tmp_path / "runs").iterdir())
    model = load_keypoint_fusion(run / "checkpoints" / "last.pt")
    assert model.config.use_world and not model.config.use_camera
    c = load_detection_cache(path)
    seen = c.found[:, 0]  # an uncalibrated model needs view 0
    a = fuse_keypoints(model, c.joints_2d, c.confidence, joints_3d=world)
    b = fuse_keypoints(model, c.joints_2d, c.confidence)  # without the 3D hands it still runs
    assert torch.equal(a.covered, torch.from_numpy(seen)) and torch.isfinite(a.joints_rel[a.covered]).all()
    assert (a.joints_rel[a.covered] - b.joints_rel[b.covered]).abs().max() > 1e-6
