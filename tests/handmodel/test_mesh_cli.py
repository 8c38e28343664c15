"""``handmvnet mesh`` end to end, and its bad-input handling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from _handmodel_poses import plausible_hands

from handmvnet.cli import main
from handmvnet.handmodel import load_hand_model


@pytest.fixture(scope="module")
def joints():
    model = load_hand_model("open").double()
    return plausible_hands(model, 5, seed=0)[0].numpy()


def test_mesh_end_to_end_with_obj(tmp_path, joints, capsys):
    src = tmp_path / "j.npz"
    np.savez(src, joints=joints.astype(np.float32))
    out = tmp_path / "sub" / "m.npz"
    rc = main(["mesh", "--joints", str(src), "--out", str(out), "--obj", str(tmp_path / "obj"),
               "--batch-size", "2"])
    assert rc == 0
    with np.load(out) as f:
        v, faces, posed = f["vertices"], f["faces"], f["joints"]
    model = load_hand_model("open")
    assert v.shape == (5, model.num_vertices, 3) and faces.shape == tuple(model.faces.shape)
    assert posed.shape == (5, 21, 3)
    assert np.abs(posed - joints).max() < 1e-5
    objs = sorted((tmp_path / "obj").glob("*.obj"))
    assert len(objs) == 5
    mesh = trimesh.load(objs[3], process=False)
    np.testing.assert_allclose(mesh.vertices, v[3], atol=1e-6)
    assert "joint error" in capsys.readouterr().out


def test_mesh_left_side(tmp_path, joints):
    src = tmp_path / "j.npz"
    np.savez(src, joints=joints * [-1, 1, 1])
    out = tmp_path / "m.npz"
    assert main(["mesh", "--joints", str(src), "--out", str(out), "--side", "left"]) == 0
    with np.load(out) as f:
        assert np.abs(f["joints"] - joints * [-1, 1, 1]).max() < 1e-5


def _bad(tmp_path, capsys, args):
    rc = main(["mesh", *args, "--out", str(tmp_path / "o.npz")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_bad_input_is_one_line_and_exit_2(tmp_path, joints, capsys):
    p = tmp_path / "nan.npz"
    j = joints.copy()
    j[1, 3, 2] = np.nan
    np.savez(p, joints=j)
    err = _bad(tmp_path, capsys, ["--joints", str(p)])
    assert "NaN" in err and str(p) in err
    p = tmp_path / "shape.npz"
    np.savez(p, joints=joints[:, :20])
    assert "shape" in _bad(tmp_path, capsys, ["--joints", str(p)])
    p = tmp_path / "key.npz"
    np.savez(p, points=joints)
    assert "missing key" in _bad(tmp_path, capsys, ["--joints", str(p)])
    assert "not found" in _bad(tmp_path, capsys, ["--joints", str(tmp_path / "none.npz")])
    p = tmp_path / "left.npz"
    np.savez(p, joints=joints * [-1, 1, 1])
    err = _bad(tmp_path, capsys, ["--joints", str(p)])
    assert "left hands" in err and str(p) in err
    good = tmp_path / "good.npz"
    np.savez(good, joints=joints)
    assert "--mano-dir" in _bad(tmp_path, capsys, ["--joints", str(good), "--model", "mano"])
    assert "MANO_RIGHT.pkl" in _bad(tmp_path, capsys, ["--joints", str(good), "--model", "mano",
                                                        "--mano-dir", str(tmp_path)])
    p = tmp_path / "empty.npz"
    np.savez(p, joints=np.zeros((0, 21, 3)))
    assert "no hands" in _bad(tmp_path, capsys, ["--joints", str(p)])
