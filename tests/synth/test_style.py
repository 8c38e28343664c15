"""The two styles: realistic (the default) has a forearm, shadows, held objects and AO, classic keeps the
old look without them; both render motion sequences; the style is checked and old folders still resume
with --style classic."""

import json

import numpy as np
import pytest

from handmvnet.cli import main
from handmvnet.data.native import read_sample
from handmvnet.errors import InputError
from handmvnet.synth.generate import STYLES, SampleGenerator, SynthConfig, generate_dataset, render_sequences
from handmvnet.synth.renderer import ARM_ID, BACKDROP_ID, HAND_ID, OCCLUDER_ID, Renderer
from handmvnet.synth.sequence import _sequence, frame_joints, read_sequences

SIZE = (64, 48)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def generator(renderer, style, **kw):
    cfg = SynthConfig(rig="dexycb", image_size=SIZE, occluder_probability=1.0, table_probability=1.0,
                      style=style, **kw)
    return SampleGenerator(cfg, renderer=renderer)


class CountShadowMaps:
    def __init__(self, renderer):
        self.calls, self.inner = 0, renderer.shadow_maps

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.inner(*args, **kwargs)


def test_classic_has_no_forearm_shadows_ao_or_held_objects(renderer, monkeypatch):
    gen = generator(renderer, "classic")
    floating = 0
    for index in range(6):
        _, _, objects, _, _, _ = gen.compose(index)
        assert gen.held is None  # no grasp of an object
        ids = [o.object_id for o in objects]
        assert ids[0] == HAND_ID and ARM_ID not in ids and set(ids) <= {HAND_ID, OCCLUDER_ID, BACKDROP_ID}
        assert not any(o.material.realistic or o.material.skin for o in objects)  # plain Blinn-Phong
        assert all(o.ao is None for o in objects)
        floating += ids.count(OCCLUDER_ID)
    assert floating > 0  # classic occluders are the old floating primitives
    spy = CountShadowMaps(renderer)
    monkeypatch.setattr(renderer, "shadow_maps", spy)
    sample = gen.make(0)
    assert len(sample.images) == gen.num_views and spy.calls == 0


def test_realistic_has_forearm_shadows_ao_and_held_objects(renderer, monkeypatch):
    gen = generator(renderer, "realistic")
    held = 0
    for index in range(6):
        _, _, objects, _, _, _ = gen.compose(index)
        held += gen.held is not None
        ids = [o.object_id for o in objects]
        assert ids[:2] == [HAND_ID, ARM_ID]
        assert all(o.material.realistic for o in objects) and objects[0].material.skin
        assert all(o.ao is not None and o.ao.min() < 1.0 for o in objects[:2])  # occluded somewhere
    assert held >= 4  # grasps are the rule with occluder_probability 1
    spy = CountShadowMaps(renderer)
    monkeypatch.setattr(renderer, "shadow_maps", spy)
    gen.make(0)
    assert spy.calls == 1  # once per sample, for every view


@pytest.mark.parametrize("style", STYLES)
def test_sequences_in_both_styles(tmp_path, renderer, style):
    root = tmp_path / style
    render_sequences(root, sequences=2, frames=3, fps=10.0, rig="mvhand", image_size=SIZE, seed=5,
                     image_format="png", style=style)
    assert [len(v) for v in read_sequences(root)["sequences"].values()] == [3, 3]
    gen = SampleGenerator(SynthConfig(rig="mvhand", image_size=SIZE, seed=5, image_format="png",
                                      sequence_frames=3, fps=10.0, style=style), renderer=renderer)
    want = frame_joints(gen, 1, np.arange(3) / 10.0)
    got = np.stack([read_sample(root, 3 + k)["joints_world"] for k in range(3)])
    np.testing.assert_allclose(got, want, atol=1e-5)  # frames in order, on the sequence's trajectory
    assert np.abs(got[2] - got[0]).max() > 1e-3  # it moves
    seq = _sequence(gen, 1)
    assert seq["skin"].realistic == (style == "realistic")
    assert (seq["bend"] is None) == (style == "classic")  # a forearm only in the realistic style
    meta = json.loads((root / "meta.json").read_text())["synth"]
    assert meta.get("style", "classic") == style


def test_style_is_checked(tmp_path, capsys):
    with pytest.raises(InputError, match="unknown style 'glossy'"):
        SampleGenerator(SynthConfig(style="glossy"))
    with pytest.raises(InputError, match="unknown style"):
        generate_dataset(SynthConfig(style="glossy"), tmp_path / "x", 1, progress=False)
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", str(tmp_path / "y"), "--samples", "1", "--style", "glossy"])
    assert e.value.code == 2
    assert "--style" in capsys.readouterr().err


@pytest.mark.parametrize("argv,message", [
    (["--sleeves", "1.5", "--style", "realistic"], "--sleeves must be a probability in [0, 1], got 1.5"),
    (["--sleeves", "0.5", "--style", "classic"], "--sleeves needs --style realistic"),
    (["--wide-poses", "-0.1", "--style", "realistic"],
     "--wide-poses must be a probability in [0, 1], got -0.1"),
    (["--wide-poses", "0.5", "--style", "classic"], "--wide-poses needs --style realistic"),
    (["--occluders", "1.5"], "--occluders must be a probability in [0, 1], got 1.5"),
])
def test_synth_probability_flags_are_checked(tmp_path, capsys, argv, message):
    assert main(["synth", "--out", str(tmp_path / "s"), "--samples", "1", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "s").exists()


def test_settings_added_later_are_left_out_of_old_fingerprints():
    # a folder written before --style and --sequence existed (classic, the default then) carries neither
    # key: it must still resume with --style classic
    old = SynthConfig(rig="mvhand", seed=3, style="classic").fingerprint()
    assert "style" not in old and "sequence_frames" not in old and "fps" not in old
    assert SynthConfig(rig="mvhand", seed=3).fingerprint()["style"] == "realistic"  # the default now
    assert SynthConfig(rig="mvhand", seed=3, style="classic",
                       sequence_frames=4).fingerprint()["sequence_frames"] == 4
    assert "sleeve_probability" not in old  # sleeves off: the folders of earlier versions resume
    assert SynthConfig(rig="mvhand", seed=3, style="realistic",
                       sleeve_probability=0.4).fingerprint()["sleeve_probability"] == 0.4
    assert "wide_poses" not in old
    assert SynthConfig(rig="mvhand", style="realistic", wide_poses=0.3).fingerprint()["wide_poses"] == 0.3


def test_a_classic_folder_of_an_earlier_version_says_how_to_resume(tmp_path, capsys):
    out = tmp_path / "old"
    args = ["synth", "--out", str(out), "--rig", "mvhand", "--image-size", "64x48", "--samples", "1",
            "--quiet"]
    assert main(args + ["--style", "classic"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert "style" not in meta["synth"]  # what an earlier version, whose default was classic, wrote
    capsys.readouterr()
    assert main(args + ["--samples", "2"]) == 2  # today's default is realistic
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rendered in the classic style" in err[0] and "add --style classic" in err[0]
    assert main(args + ["--samples", "2", "--seed", "9"]) == 2  # another difference: the general line
    assert "other synth settings" in capsys.readouterr().err
    assert main(args + ["--samples", "2", "--style", "classic"]) == 0
    assert "1 sample(s) rendered, 1 already there" in capsys.readouterr().out


def test_wide_poses_take_their_share_of_the_free_hands(renderer):
    """With ``wide_poses`` p, a free hand of the realistic style is the classic sampler's pose with
    probability p (the same draw the classic style makes from that point of the stream), else the prior's."""
    from handmvnet.synth import poses as P

    towards = np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9])
    for share, low, high in ((0.0, 0, 0), (0.4, 0.25, 0.55), (1.0, 1, 1)):
        gen = generator(renderer, "realistic", wide_poses=share)
        rng, wide = np.random.default_rng(7), 0
        for _ in range(60):
            copy = np.random.default_rng()
            copy.bit_generator.state = rng.bit_generator.state
            angles, rot = gen.free_pose(rng, towards, np.ones(20))
            if share > 0:
                copy.random()
            classic = P.angles_to_array(P.sample_angles(copy))
            same = np.allclose(angles, classic) and np.allclose(
                rot, P.facing_rotation(copy, gen.axes["palm_normal"], towards))
            wide += same
            np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert low <= wide / 60 <= high, (share, wide)
