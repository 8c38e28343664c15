"""Motion sequences: smooth (bounded acceleration), within joint limits, deterministic, frame order."""

import json
from pathlib import Path

import numpy as np
import pytest

from handmvnet.cli import main
from handmvnet.data.native import list_samples, read_sample, read_splits
from handmvnet.errors import DatasetError, InputError
from handmvnet.synth import poses as P
from handmvnet.synth.generate import SampleGenerator, SynthConfig, render_sequences
from handmvnet.synth.sequence import _sequence, frame_joints, read_sequences

SIZE = (64, 48)


@pytest.fixture(scope="module")
def gen():
    g = SampleGenerator(SynthConfig(rig="dexycb", image_size=SIZE, sequence_frames=90, fps=30.0, seed=3))
    yield g
    g.renderer.close()


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_motion_is_smooth_and_moves(gen):
    # Sampled at 480 fps a jump of 1 mm between two frames alone would read as 230 m/s²: the bound
    # below (100 m/s², about the peak of fast human hand movements) holds only for continuous motion.
    fps = 480.0
    peak_speed = 0.0
    for s in range(4):
        t = np.arange(0.0, 89 / 30, 1 / fps)
        j = frame_joints(gen, s, t)  # (T, 21, 3)
        assert np.isfinite(j).all()
        speed = np.linalg.norm(np.diff(j, axis=0), axis=-1) * fps
        acc = np.linalg.norm(np.diff(j, 2, axis=0), axis=-1) * fps**2
        assert acc.max() < 100.0, f"sequence {s}: joint acceleration {acc.max():.0f} m/s²"
        assert speed.max() < 4.0
        # it moves: the wrist travels, the fingers articulate
        assert np.ptp(j[:, 0], axis=0).max() > 0.02
        peak_speed = max(peak_speed, float(speed.max()))
    # occasional fast motion: some joint of some sequence moves faster than 0.4 m/s
    assert peak_speed > 0.4


def test_angles_stay_within_limits(gen):
    traj = _sequence(gen, 1)["trajectory"]
    angles, rot, _ = traj.at(np.linspace(traj.start, traj.end, 400))
    levels = [P.level_name(f, P.FINGER16[f].index(k)) for k in range(1, 16) for f in P.FINGER16
              if k in P.FINGER16[f]]
    lo = np.array([[P.LIMITS[lv][i][0] for i in range(3)] for lv in levels])
    hi = np.array([[P.LIMITS[lv][i][1] for i in range(3)] for lv in levels])
    assert (angles >= lo - 1e-9).all() and (angles <= hi + 1e-9).all()
    eye = np.broadcast_to(np.eye(3), rot.shape)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), eye, atol=1e-9)


def test_trajectory_is_a_function_of_time_not_of_fps(gen):
    other = SampleGenerator(SynthConfig(rig="dexycb", image_size=SIZE, sequence_frames=179, fps=60.0, seed=3),
                            renderer=gen.renderer)
    # frame k at 30 fps and frame 2k at 60 fps are the same instant of the same motion
    a = frame_joints(gen, 2, np.arange(0, 39) / 30)
    b = frame_joints(other, 2, np.arange(0, 78, 2) / 60)
    np.testing.assert_allclose(a, b, atol=1e-9)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("seq") / "a"
    render_sequences(root, sequences=3, frames=4, fps=15.0, rig="mvhand", image_size=SIZE, seed=9,
                     image_format="png", split_fractions=(0.34, 0.33, 0.33))
    return root


def test_frames_on_disk_in_order(rendered, gen):
    seqs = read_sequences(rendered)
    assert seqs["fps"] == 15.0
    assert seqs["sequences"] == {f"seq_{s:04d}": [f"{4 * s + k:06d}" for k in range(4)] for s in range(3)}
    assert list_samples(rendered) == [f"{i:06d}" for i in range(12)]
    # splits keep sequences whole
    splits = read_splits(rendered)
    for ids in seqs["sequences"].values():
        assert sum(set(ids) <= set(part) for part in splits.values()) == 1
    # labels are the trajectory's joints at k / fps, and the camera background is static
    g = SampleGenerator(SynthConfig(rig="mvhand", image_size=SIZE, seed=9, image_format="png",
                                    sequence_frames=4, fps=15.0), renderer=gen.renderer)
    want = frame_joints(g, 1, np.arange(4) / 15.0)
    got = np.stack([read_sample(rendered, 4 + k)["joints_world"] for k in range(4)])
    np.testing.assert_allclose(got, want, atol=1e-5)
    a, b = (read_sample(rendered, 4 + k) for k in (0, 3))
    assert np.abs(a["joints_world"] - b["joints_world"]).max() > 1e-3  # the hand moved
    bg = (a["masks"][0] == 0) & (b["masks"][0] == 0)
    diff = np.abs(a["images"][0].astype(float) - b["images"][0].astype(float))[bg].mean()
    assert diff < 12  # the same background and exposure; only the sensor noise differs


def test_deterministic_any_worker_count(rendered, tmp_path):
    again = tmp_path / "again"
    render_sequences(again, sequences=3, frames=4, fps=15.0, rig="mvhand", image_size=SIZE, seed=9,
                     image_format="png", split_fractions=(0.34, 0.33, 0.33), workers=2)
    assert files(again) == files(rendered)
    other = tmp_path / "other"
    render_sequences(other, sequences=1, frames=4, fps=15.0, rig="mvhand", image_size=SIZE, seed=10,
                     image_format="png")
    assert not np.allclose(read_sample(other, 0)["joints_world"], read_sample(rendered, 0)["joints_world"])


def test_cli_sequence_flags(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["synth", "--out", str(out), "--samples", "5", "--sequence", "3", "--fps", "10", "--rig", "random",
            "--views", "2", "--image-size", "48x40", "--quiet"]
    assert main(args) == 0
    seqs = read_sequences(out)
    assert seqs["fps"] == 10.0 and [len(v) for v in seqs["sequences"].values()] == [3, 2]
    # a random rig is drawn once per sequence: the frames of one sequence share their cameras
    c = [read_sample(out, i)["cam_from_world"] for i in (0, 2, 3)]
    np.testing.assert_allclose(c[0], c[1], atol=0)
    assert not np.allclose(c[0], c[2])
    assert main(args[:-1] + ["--sequence", "1", "--quiet"]) == 2
    assert "at least 2 frames" in capsys.readouterr().err


def test_bad_sequences_file(tmp_path):
    assert read_sequences(tmp_path) is None
    (tmp_path / "sequences.json").write_text(json.dumps({"fps": 0, "sequences": {}}))
    with pytest.raises(DatasetError, match="sequences.json"):
        read_sequences(tmp_path)
    with pytest.raises(InputError):
        render_sequences(tmp_path / "x", sequences=1, frames=1)


def test_the_arm_on_the_table_moves_with_the_hand():
    """Where the forearm lies on the table its far end moves from frame to frame no more than the far
    end of the same arm held free (a laid arm that jumped from side to side would move far more)."""
    from handmvnet.synth import scene as S
    from handmvnet.synth.anatomy import pose_forearm
    from handmvnet.synth.compose import _static, hand_scale
    from handmvnet.synth.sequence import frame_scene

    g = SampleGenerator(SynthConfig(rig="mvhand", image_size=SIZE, sequence_frames=30, fps=30.0, seed=0,
                                    style="realistic"))
    rest = _static(g)["forearm"][0]
    laid_frames = 0
    for s in range(8):
        ends = []
        for k in range(30):
            seq, joints, _, objects, _ = frame_scene(g, s * 30 + k)
            if seq["table"] is None:
                break
            rot = seq["trajectory"].at(seq["trajectory"].start + k / 30.0)[1]
            bend = S.following_bend(rot, seq["rotation0"], seq["bend"], g.config.side)
            free = pose_forearm(rest, bend, rot, joints[0], hand_scale(g, joints), g.config.side)
            laid = objects[1].vertices
            assert laid[:, 2].min() >= float(seq["table"].vertices[0, 2])
            laid_frames += not np.allclose(laid, free)
            ends.append((free[-1], laid[-1]))
        for (f0, l0), (f1, l1) in zip(ends[:-1], ends[1:]):
            assert np.linalg.norm(l1 - l0) <= np.linalg.norm(f1 - f0) + 0.02, f"sequence {s}"
    assert laid_frames > 60  # the arm did lie on the table in many frames
    g.renderer.close()


def test_a_turning_hand_drags_its_forearm_part_of_the_way():
    """Turning about the forearm's own axis (pronation) leaves the arm where it was; a turn across it
    swings the arm by half as much, the wrist bending the rest within its range; a turn of up to 170°
    moves the arm continuously and never further than the hand's turn would carry a rigid one."""
    from handmvnet.geometry.rotations import rotvec_to_matrix
    from handmvnet.synth import scene as S
    from handmvnet.synth.anatomy import wrist_bend

    def angle(u, v):
        return float(np.degrees(np.arccos(np.clip(u @ v, -1.0, 1.0))))

    rot0 = rotvec_to_matrix(np.array([0.3, -1.1, 0.4]))
    for side in ("right", "left"):
        bend0 = wrist_bend(0.3, -0.1)
        a0 = S.forearm_axis(rot0, bend0, side)
        twist = rotvec_to_matrix(a0 * 1.2) @ rot0  # 69° about the arm itself
        untouched = S.forearm_axis(twist, S.following_bend(twist, rot0, bend0, side), side)
        np.testing.assert_allclose(untouched, a0, atol=1e-9)
        # a turn about the wrist's flexion axis: the wrist flexes 20° of it back (from its 17°)
        flexion_axis = rot0 @ S._arm_mirror(side) @ wrist_bend(0.0, -0.1) @ np.array([0.0, 0.0, 1.0])
        swung = rotvec_to_matrix(flexion_axis * np.radians(40.0)) @ rot0
        bend = S.following_bend(swung, rot0, bend0, side)
        assert angle(S.forearm_axis(swung, bend, side), a0) == pytest.approx(20.0, abs=1e-6)
        across = np.cross(a0, [0.0, 0.0, 1.0])
        across /= np.linalg.norm(across)
        previous = a0
        for deg in np.arange(2.0, 170.1, 2.0):
            r = rotvec_to_matrix(across * np.radians(deg)) @ rot0
            a = S.forearm_axis(r, S.following_bend(r, rot0, bend0, side), side)
            assert angle(a, previous) <= 2.0 + 1e-6  # continuous: no more than the turn's own step
            assert angle(a, a0) <= deg + 1e-6
            previous = a
