"""The realism meter on a rendered set, with a stand-in detector whose answers are known (MediaPipe itself
is measured by the command, not here): the detection rule, the 2D errors and the MediaPipe-DLT path."""

import json

import numpy as np
import pytest

import handmvnet.detectors as detectors
from handmvnet.cli import main
from handmvnet.data.native import list_samples, read_sample
from handmvnet.data.native_adapter import labelled_inside
from handmvnet.detectors import HandDetection, HandDetector
from handmvnet.detectors.base import tight_box
from handmvnet.synth.generate import SynthConfig, generate_dataset
from handmvnet.synth.meter import box_iou, measure, unhidden_fraction


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("meter") / "set"
    # classic: a hand with nothing else in the picture (the realistic style's forearm: a test of its own)
    generate_dataset(SynthConfig(rig="mvhand", image_size=(192, 144), seed=21, occluder_probability=0.0,
                                 style="classic"), root, 3, progress=False)
    return root


class ScriptedDetector(HandDetector):
    """Answers view after view from the labels: the truth moved by ``shift`` px, nothing for the views in
    ``missing`` and a hand 150 px away (another hand in the picture) for those in ``elsewhere``."""

    def __init__(self, root, shift=(0.0, 0.0), missing=(), elsewhere=()):
        self.truth = [j for sid in list_samples(root) for j in read_sample(root, sid)["joints_2d"]]
        self.shift, self.missing, self.elsewhere = np.asarray(shift), set(missing), set(elsewhere)
        self.calls, self.boxes = 0, []

    def detect(self, image, box=None):
        k = self.calls
        self.calls += 1
        self.boxes.append(box)
        if k in self.missing:
            return []
        j = self.truth[k].astype(np.float64) + self.shift + (150.0 if k in self.elsewhere else 0.0)
        return [HandDetection(j, np.ones(21), "right", 0.9, 0.9, tight_box(j))]


def whole_views(root):
    return [bool(v) for sid in list_samples(root) for v in labelled_inside(read_sample(root, sid)).all(-1)]


def test_found_views_and_their_errors(rendered):
    whole = whole_views(rendered)
    flat = [k for k, w in enumerate(whole) if w]
    assert len(flat) >= 6  # the mvhand rig sees the whole hand in most views
    det = ScriptedDetector(rendered, shift=(3.0, -4.0), missing=flat[:1], elsewhere=flat[1:2])
    r = measure(rendered, det)
    assert det.calls == r.views == len(whole)
    assert r.views_whole_hand == len(flat) and r.found == len(flat) - 2  # a miss and a hand elsewhere
    assert r.detection_rate == pytest.approx((len(flat) - 2) / len(flat), abs=1e-12)
    assert r.median_2d_px == pytest.approx(5.0, abs=1e-4)  # |(3, -4)| for every joint
    assert r.median_view_2d_px == pytest.approx(5.0, abs=1e-4)
    np.testing.assert_allclose(r.per_joint_px, 5.0, atol=1e-4)


def test_dlt_of_exact_detections_recovers_the_joints(rendered):
    r = measure(rendered, ScriptedDetector(rendered))
    assert r.detection_rate == 1.0 and r.median_2d_px < 1e-4
    assert r.dlt_samples == r.samples == 3
    assert r.dlt_mpjpe_mm < 0.5  # float32 labels through the rig's distortion


def test_search_inside_the_labelled_box(rendered):
    det = ScriptedDetector(rendered)
    assert measure(rendered, det).detection_rate == 1.0 and all(b is None for b in det.boxes)
    det = ScriptedDetector(rendered)
    measure(rendered, det, search="labels")
    boxes, truth = np.stack(det.boxes), np.stack(det.truth).astype(np.float64)
    side = np.ptp(truth, axis=1).max(-1)  # the joints' larger extent per view
    np.testing.assert_allclose(boxes[:, 2] - boxes[:, 0], 2.0 * side, rtol=1e-6)  # twice it, square
    np.testing.assert_allclose(boxes[:, 3] - boxes[:, 1], 2.0 * side, rtol=1e-6)
    centre = 0.5 * (truth.min(1) + truth.max(1))
    np.testing.assert_allclose(0.5 * (boxes[:, :2] + boxes[:, 2:]), centre, atol=1e-6)
    with pytest.raises(ValueError, match="search"):
        measure(rendered, ScriptedDetector(rendered), search="everywhere")


class TrackingDetector(ScriptedDetector):
    """The scripted answers, through ``detect_tracked`` only (as MediaPipe's tracker on a still frame)."""

    def __init__(self, root, **kw):
        super().__init__(root, **kw)
        self.tracked = 0

    def detect(self, image, box=None):
        raise AssertionError("search='tracked' must not call detect")

    def detect_tracked(self, image):
        self.tracked += 1
        return super().detect(image)


def test_search_tracked_uses_the_tracker(rendered):
    flat = [k for k, w in enumerate(whole_views(rendered)) if w]
    det = TrackingDetector(rendered, shift=(0.0, 1.5), missing=flat[:1])
    r = measure(rendered, det, search="tracked")
    assert det.tracked == r.views and r.found == len(flat) - 1
    assert r.median_2d_px == pytest.approx(1.5, abs=1e-4)
    with pytest.raises(ValueError, match="tracker"):  # a detector without one
        measure(rendered, ScriptedDetector(rendered), search="tracked")


def test_box_iou():
    a = np.array([0.0, 0.0, 10.0, 10.0])
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, a + 5.0) == pytest.approx(25.0 / 175.0)
    assert box_iou(a, a + 20.0) == 0.0


def test_command_prints_and_writes_the_figures(rendered, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(detectors, "build_detector", lambda *a, **k: ScriptedDetector(rendered, (0.0, 2.0)))
    out = tmp_path / "look.json"
    assert main(["synth-meter", "--data", str(rendered), "--json", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "detection rate" in text and "100.0%" in text and "thumb" in text
    body = json.loads(out.read_text())
    assert body["detection_rate"] == 1.0 and body["median_2d_px"] == pytest.approx(2.0, abs=1e-4)


def test_command_errors_are_one_line(tmp_path, capsys):
    assert main(["synth-meter", "--data", str(tmp_path / "none")]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    assert main(["synth-meter", "--data", str(tmp_path), "--max-samples", "0"]) == 2
    assert "--max-samples" in capsys.readouterr().err


class PartlyWrongDetector(ScriptedDetector):
    """The truth, with MediaPipe's thumb CMC and the fingertips moved by 10 px and every other joint exact."""

    def detect(self, image, box=None):
        [d] = super().detect(image, box)
        j = d.joints_2d.copy()
        j[[1, 4, 8, 12, 16, 20], 0] += 10.0
        return [HandDetection(j, np.ones(21), "right", 0.9, 0.9, tight_box(j))]


def test_errors_on_agreed_joints_and_relative_to_the_hand(rendered):
    r = measure(rendered, PartlyWrongDetector(rendered))
    assert r.median_2d_agreed_px == pytest.approx(0.0, abs=1e-4)  # only the convention joints are off
    np.testing.assert_allclose(np.array(r.per_joint_px)[[1, 4, 8, 12, 16, 20]], 10.0, atol=1e-4)
    r = measure(rendered, ScriptedDetector(rendered, shift=(3.0, -4.0)))
    samples = [read_sample(rendered, sid) for sid in list_samples(rendered)]
    diag = [np.hypot(*np.ptp(j.astype(np.float64), axis=0)) for s in samples
            for j, w in zip(s["joints_2d"], labelled_inside(s).all(-1)) if w]
    assert r.median_view_2d_rel == pytest.approx(float(np.median(5.0 / np.array(diag))), rel=1e-4)


def test_unhidden_fraction_counts_what_other_objects_hide(rendered):
    s = read_sample(rendered, list_samples(rendered)[0])
    full = unhidden_fraction(s)
    assert full.shape == (len(s["images"]),) and (full >= 0.97).all()  # nothing but the hand: unhidden
    s["masks"] = [np.zeros_like(m) for m in s["masks"]]
    np.testing.assert_allclose(unhidden_fraction(s), 0.0)
    # a stand-in object over the right half of the hand's box in view 0: about half the hand hidden
    s = read_sample(rendered, list_samples(rendered)[0])
    m = s["masks"][0].copy()
    box = tight_box(s["joints_2d"][0])
    m[:, int(round(0.5 * (box[0] + box[2]))):] = 0
    s["masks"][0] = m
    half = unhidden_fraction(s)[0]
    assert 0.25 < half < 0.75
    s.pop("vertices_world")
    assert unhidden_fraction(s) is None


def test_views_with_a_hidden_hand_are_counted_apart(rendered, tmp_path):
    import shutil

    import cv2

    root = tmp_path / "hidden"
    shutil.copytree(rendered, root)
    whole = whole_views(root)
    first = whole.index(True)
    v = len(read_sample(root, list_samples(root)[0])["images"])
    sid, view = list_samples(root)[first // v], first % v
    mask_path = root / "samples" / sid / f"mask_{view}.png"
    cv2.imwrite(str(mask_path), np.zeros(cv2.imread(str(mask_path)).shape[:2], np.uint8))  # hand covered
    flat = [k for k, w in enumerate(whole) if w]
    r = measure(root, ScriptedDetector(root, missing=flat[1:2]))
    assert r.views_whole_hand == len(flat) and r.views_unhidden == len(flat) - 1
    assert r.found == len(flat) - 1 and r.found_unhidden == len(flat) - 2
    assert r.detection_rate_unhidden == pytest.approx((len(flat) - 2) / (len(flat) - 1), abs=1e-12)
    assert "hand unhidden" in r.table("x")


def test_the_forearm_does_not_hide_the_hand(tmp_path):
    """With a forearm (realistic style), the stub of the hand mesh behind the wrist lies inside the arm;
    it does not count, so a free hand stays unhidden in the views that see it whole, and counting the
    stub would call it hidden."""
    root = tmp_path / "arm"
    generate_dataset(SynthConfig(rig="mvhand", image_size=(320, 240), seed=4, occluder_probability=0.0,
                                 table_probability=0.0, style="realistic"), root, 2, progress=False)
    for sid in list_samples(root):
        s = read_sample(root, sid, masks=True)
        whole = labelled_inside(s).all(-1).astype(bool)
        assert whole.any()
        assert (unhidden_fraction(s)[whole] >= 0.9).all()
        s.pop("joints_world")  # every vertex counted: the stub inside the arm is "hidden"
        assert (unhidden_fraction(s)[whole] < 0.97).all()
