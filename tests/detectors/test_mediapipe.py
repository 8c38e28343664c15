"""MediaPipe Hands end to end on rendered samples: needs the 'mediapipe' extra and the model bundle
(``handmvnet detector setup``); skipped, with the reason, where either is missing. The error paths
run everywhere."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handmvnet.cli import main
from handmvnet.detectors import bundle
from handmvnet.errors import InputError


def _real_model() -> Path | None:
    try:
        return bundle.resolve_model()
    except bundle.ModelMissingError:
        return None


def _have_mediapipe() -> bool:
    try:
        from handmvnet.detectors.mediapipe_hands import import_mediapipe

        import_mediapipe()
        return True
    except ImportError:
        return False


MODEL = _real_model()
needs_real = pytest.mark.skipif(
    not _have_mediapipe() or MODEL is None,
    reason="needs the 'mediapipe' extra (pip install -e '.[mediapipe]') and the model bundle "
           "('handmvnet detector setup')" if not _have_mediapipe() else
           f"no MediaPipe hand model in the cache ({bundle.default_bundle_path()}): run "
           "'handmvnet detector setup'")


def _render(root: Path, side: str, samples: int = 6, seed: int = 5) -> Path:
    """Classic renders of the mvhand preset (4 cameras on a frontal arc, 640 × 480), all in the test split
    (the style the bounds below were measured on)."""
    cmd = [sys.executable, "-m", "handmvnet", "synth", "--out", str(root), "--style", "classic",
           "--rig", "mvhand", "--samples", str(samples), "--seed", str(seed), "--side", side,
           "--split-fractions", "0,0,1", "--quiet"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=180)
    return root


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    base = tmp_path_factory.mktemp("mp")
    return {side: _render(base / side, side) for side in ("right", "left")}


def test_missing_extra_is_one_line(monkeypatch):
    from handmvnet.detectors import mediapipe_hands

    monkeypatch.setitem(sys.modules, "mediapipe", None)  # makes 'import mediapipe' fail
    with pytest.raises(mediapipe_hands.ExtraMissingError, match=r"pip install 'handmvnet\[mediapipe\]'"):
        mediapipe_hands.import_mediapipe()


def test_missing_model_named_before_mediapipe_loads(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HANDMVNET_CACHE", str(tmp_path))
    from handmvnet.detectors import build_detector

    with pytest.raises(bundle.ModelMissingError, match="handmvnet detector setup"):
        build_detector("mediapipe")
    img = tmp_path / "a.png"
    import cv2

    cv2.imwrite(str(img), np.zeros((48, 64, 3), np.uint8))
    assert main(["detector", "detect", str(img)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no MediaPipe hand model" in err[0]


def test_native_info_lines_are_dropped_and_the_rest_kept(capfd):
    import os

    from handmvnet.detectors.mediapipe_hands import native_info_filtered

    print("before", file=sys.stderr)
    with native_info_filtered():
        os.write(2, b"INFO: [environment.cc:36] Creating LiteRT environment\n")
        os.write(2, b"W0000 00:00 a real warning\nINFO: Created TensorFlow Lite XNNPACK delegate\n")
    print("after", file=sys.stderr)
    err = capfd.readouterr().err.splitlines()
    assert err == ["before", "W0000 00:00 a real warning", "after"]


def test_native_info_filter_restores_stderr_when_the_block_raises(capfd):
    import os

    from handmvnet.detectors.mediapipe_hands import native_info_filtered

    with pytest.raises(RuntimeError, match="load failed"):
        with native_info_filtered():
            os.write(2, b"E0000 model: bad magic\n")
            raise RuntimeError("load failed")
    os.write(2, b"still stderr\n")
    assert capfd.readouterr().err.splitlines() == ["E0000 model: bad magic", "still stderr"]


def test_native_info_filter_from_several_threads_leaves_stderr_as_it_was(capfd):
    import os
    import threading
    import time

    from handmvnet.detectors.mediapipe_hands import native_info_filtered

    def load(k: int) -> None:
        with native_info_filtered():
            os.write(2, f"INFO: loading {k}\n".encode())
            time.sleep(0.02)  # overlap the threads' blocks
            os.write(2, f"E0000 thread {k} warning\n".encode())

    threads = [threading.Thread(target=load, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    os.write(2, b"after\n")
    err = capfd.readouterr().err.splitlines()
    assert sorted(err[:-1]) == [f"E0000 thread {k} warning" for k in range(4)] and err[-1] == "after"


def test_native_info_filter_nests_in_one_thread(capfd):
    """A detector's __del__ may close it (a filtered block) while the same thread builds another."""
    import os
    import threading

    from handmvnet.detectors.mediapipe_hands import native_info_filtered

    def nested() -> None:
        with native_info_filtered():
            os.write(2, b"INFO: outer\nE0000 outer\n")
            with native_info_filtered():
                os.write(2, b"INFO: inner\nE0000 inner\n")

    t = threading.Thread(target=nested, daemon=True)  # a deadlock fails the test instead of hanging it
    t.start()
    t.join(timeout=10)
    assert not t.is_alive(), "nested filtered blocks deadlocked"
    os.write(2, b"after\n")
    assert capfd.readouterr().err.splitlines() == ["E0000 outer", "E0000 inner", "after"]


@needs_real
def test_building_and_closing_the_detector_prints_no_native_info(capfd):
    from handmvnet.detectors import build_detector

    with build_detector("mediapipe") as det:
        det.detect(np.zeros((120, 160, 3), np.uint8))
    err = capfd.readouterr().err
    assert "INFO: " not in err, err


@needs_real
def test_detects_rendered_hands_with_their_real_side(renders):
    from handmvnet.data.registry import build_dataset
    from handmvnet.detectors import build_detector, select_hand

    with build_detector("mediapipe") as det:
        for side, root in renders.items():
            ds = build_dataset("native", root, "test")
            errs, sides, views = [], [], 0
            for i in range(len(ds)):
                s = ds.get_raw(i)
                for v, img in enumerate(s["images"]):
                    views += 1
                    d = select_hand(det.detect(img), None)
                    if d is None:
                        continue
                    assert d.joints_2d.shape == (21, 2) and d.confidence.shape == (21,)
                    assert ((d.confidence > 0) & (d.confidence <= 1)).all()
                    errs.append(np.median(np.linalg.norm(d.joints_2d - s["joints_2d"][v], axis=-1)))
                    sides.append(d.side)
            # measured on these renders: ~45 % of the views found, median 2D error ~10 px, the side right
            # in ~70-80 % of them (see docs/detector.md); the bounds leave room for other MediaPipe builds
            assert len(errs) >= views // 5, f"{side}: found {len(errs)} of {views} views"
            assert np.median(errs) < 20.0, f"{side}: median 2D error {np.median(errs):.1f} px"
            assert sides.count(side) > len(sides) / 2, f"{side} hands reported as {sides}"


@needs_real
def test_detection_inside_a_box_maps_back_to_the_image(renders):
    from handmvnet.codec import InputSpec
    from handmvnet.data.registry import build_dataset
    from handmvnet.detectors import build_detector, select_hand

    ds = build_dataset("native", renders["right"], "test")
    hits = []
    with build_detector("mediapipe") as det:
        for i in range(len(ds)):
            s = ds.get_raw(i)
            boxes = InputSpec(256, 32).boxes(s["joints_2d"], s["joints_vis"] > 0)
            for v, img in enumerate(s["images"]):
                d = select_hand(det.detect(img, boxes[v]), None)
                if d is not None:
                    hits.append(np.median(np.linalg.norm(d.joints_2d - s["joints_2d"][v], axis=-1)))
        with pytest.raises(InputError, match="detection box"):
            det.detect(s["images"][0], [10, 10, 5, 20])
    # full-image pixels again (a crop-pixel result would be off by the box's offset, ~100 px here). The
    # bound leaves room for the detector's own error on renders, which varies with the CPU's kernels
    # (median of the per-view medians 21.4 px on a 2-core AMD EPYC, under 20 px on the Intel machines)
    assert len(hits) >= 3 and np.median(hits) < 45.0, hits


@needs_real
def test_tracked_detection_stands_alone_in_image_pixels(renders):
    from handmvnet.data.registry import build_dataset
    from handmvnet.detectors import build_detector, select_hand

    ds = build_dataset("native", renders["right"], "test")
    images = [img for i in range(len(ds)) for img in ds.get_raw(i)["images"]]
    truth = [j for i in range(len(ds)) for j in ds.get_raw(i)["joints_2d"]]
    with build_detector("mediapipe") as det:
        first = [select_hand(det.detect_tracked(img), "right") for img in images]
        # again, last view first: each call holds no state from the call before it
        again = [select_hand(det.detect_tracked(img), "right") for img in images[::-1]][::-1]
        plain = [select_hand(det.detect(img), "right") for img in images]
    errs = []
    for a, b, t in zip(first, again, truth):
        assert (a is None) == (b is None)
        if a is not None:
            # the same answer on the same frame, to the detector's float noise
            np.testing.assert_allclose(a.joints_2d, b.joints_2d, atol=0.5)
            errs.append(np.median(np.linalg.norm(a.joints_2d - t, axis=-1)))
    # the tracker's second pass starts from the palm detector's hand: it finds what the image mode finds
    # (give or take a view it loses on the way) and keeps it in full-image pixels near the labels
    assert len(errs) >= sum(d is not None for d in plain) - 2 and len(errs) >= len(images) // 5
    assert np.median(errs) < 20.0, errs


@needs_real
def test_detector_to_3d_on_renders(renders):
    from handmvnet.data.registry import build_dataset
    from handmvnet.detectors import build_detector, detect_views, triangulate_joints

    ds = build_dataset("native", renders["right"], "test")
    errors = []
    with build_detector("mediapipe") as det:
        for i in range(len(ds)):
            s = ds.get_raw(i)
            found = detect_views(det, s["images"], side="right")
            pts = np.stack([f.joints_2d if f else np.full((21, 2), np.nan) for f in found])
            conf = np.stack([f.confidence if f else np.zeros(21) for f in found])
            t = triangulate_joints(pts, conf, s["intrinsics"], s["dist"], s["cam_from_ref"], method="ransac")
            if t.complete:
                errors.append(np.linalg.norm(t.joints_world - s["joints_ref"], axis=-1).mean() * 1000)
    assert errors, "no sample triangulated"
    assert np.median(errors) < 40.0, errors


@needs_real
def test_baseline_command_with_the_real_detector(renders, tmp_path, capsys):
    out = tmp_path / "b"
    rc = main(["baseline", "mediapipe-dlt", "--data", str(renders["right"]), "--out", str(out), "--quiet",
               "--no-vertices"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "MediaPipe-DLT" in text and "MediaPipe-RANSAC" in text and "/6 (" in text
    d = np.load(out / "detections.npz")
    assert d["joints_2d"].shape == (6, 4, 21, 2) and d["confidence"].shape == (6, 4, 21)
    assert d["joints_3d"].shape == (6, 4, 21, 3)  # the detector's 3D hands, NaN where not found
    assert np.array_equal(np.isfinite(d["joints_3d"]).all(-1), np.isfinite(d["joints_2d"]).all(-1))


def _similarity_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation R and the PA error (m) of the best similarity taking points a onto b."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    u, s, vt = np.linalg.svd(b0.T @ a0)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / (a0**2).sum()
    return r, float(np.linalg.norm(scale * a0 @ r.T - b0, axis=-1).mean())


@needs_real
def test_world_landmarks_are_a_metric_hand_in_the_cameras_axes(renders):
    from handmvnet.data.registry import build_dataset
    from handmvnet.detectors import build_detector, select_hand

    ds = build_dataset("native", renders["right"], "test")
    angles, errors, sizes = [], [], []
    with build_detector("mediapipe") as det:
        for i in range(len(ds)):
            s = ds.get_raw(i)
            for v, img in enumerate(s["images"]):
                d = select_hand(det.detect(img), "right", strict=True)
                if d is None:
                    continue
                assert d.joints_3d is not None and d.joints_3d.shape == (21, 3)
                c = np.asarray(s["cam_from_ref"][v])
                true = np.asarray(s["joints_ref"]) @ c[:3, :3].T + c[:3, 3]
                r, err = _similarity_fit(d.joints_3d, true)
                angles.append(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
                errors.append(err)
                sizes.append(np.linalg.norm(d.joints_3d[9] - d.joints_3d[0]))
    assert len(angles) >= 4
    # measured on 1,066 views of renders (docs/keypoint_fusion.md): rotation off the camera's axes by ~28
    # degrees and a PA error of ~21 mm (medians), wrist to middle knuckle ~9 cm. Random axes would give a
    # median angle of ~126 degrees, y-up axes ~180, other units other sizes; these few views (about 5)
    # scatter widely, hence the loose bounds
    assert np.median(angles) < 90, angles
    assert np.median(errors) < 0.04, errors
    assert 0.05 < np.median(sizes) < 0.15, sizes


@needs_real
def test_detect_in_parallel_workers_gives_the_same_detections(renders, tmp_path):
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    root = str(renders["right"])
    assert main(["keypoints", "detect", "--data", root, "--out", str(one)]) == 0
    assert main(["keypoints", "detect", "--data", root, "--out", str(two), "--workers", "2"]) == 0
    a, b = np.load(one), np.load(two)
    assert list(a["keys"]) == list(b["keys"]) and len(a["keys"]) == 6
    assert np.array_equal(np.isfinite(a["joints_2d"]), np.isfinite(b["joints_2d"]))
    # the same detector on the same images: equal up to the kernels' float noise
    np.testing.assert_allclose(a["joints_2d"], b["joints_2d"], atol=1e-3, equal_nan=True)
    np.testing.assert_allclose(a["joints_3d"], b["joints_3d"], atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(a["joints_ref"], b["joints_ref"], atol=1e-9)
    assert main(["keypoints", "detect", "--data", root, "--out", str(two), "--workers", "0"]) == 2
