"""``handmvnet metrics`` end to end on temporary files, and every bad-input case."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handmvnet import metrics
from handmvnet.cli import main


def _hands(rng, b, k=21):
    return rng.normal(scale=0.04, size=(b, k, 3)) + np.array([0.0, 0.0, 1.0])


@pytest.fixture
def files(tmp_path, rng):
    """pred / gt .npz with joints and 778 vertices, a joints-only pair, and the arrays themselves."""
    gj, gv = _hands(rng, 12), _hands(rng, 12, 778)
    pj = gj + rng.normal(size=gj.shape) * 0.008
    pv = gv + rng.normal(size=gv.shape) * 0.008
    paths = {name: tmp_path / f"{name}.npz" for name in ("pred", "gt", "pred_j", "gt_j")}
    np.savez(paths["pred"], joints=pj, vertices=pv)
    np.savez(paths["gt"], joints=gj, vertices=gv)
    np.savez(paths["pred_j"], joints=pj.astype(np.float32))
    np.savez(paths["gt_j"], joints=gj.astype(np.float32))
    return paths, (pj, gj, pv, gv)


def _run(capsys, *argv):
    rc = main(["metrics", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_table_and_json(files, capsys, tmp_path):
    paths, (pj, gj, pv, gv) = files
    out_json = tmp_path / "res.json"
    rc, out, err = _run(capsys, "--pred", paths["pred"], "--gt", paths["gt"], "--json", out_json)
    assert rc == 0 and err == ""
    res = json.loads(out_json.read_text())
    expected = metrics.evaluate(pj, gj, pv, gv)
    for key in ("mpjpe_mm", "mpjpe_rel_mm", "pa_mpjpe_mm", "auc_abs", "auc_rel", "auc_pa", "mpvpe_mm",
                "mpvpe_rel_mm", "pa_mpvpe_mm", "auc_v_abs", "auc_v_rel", "auc_v_pa"):
        assert res[key] == pytest.approx(expected[key], rel=1e-12), key
    assert res["num_samples"] == 12 and res["protocol"] == "dexycb"
    assert res["thresholds_mm"] == pytest.approx(np.linspace(0, 20, 20).tolist())
    assert f"| root-relative (mm) | {expected['mpjpe_rel_mm']:.2f} | {expected['mpvpe_rel_mm']:.2f} |" in out
    assert "vertices" in out


@pytest.mark.parametrize(("args", "max_mm", "steps"), [
    (["--protocol", "official"], 50, 100),
    (["--protocol", "ho3d"], 50, 20),
    (["--protocol", "mvhand"], 20, 20),
    (["--auc-max-mm", "30", "--auc-steps", "7"], 30, 7),
    (["--auc-steps", "11"], 20, 11),
])  # fmt: skip
def test_threshold_options(files, capsys, tmp_path, args, max_mm, steps):
    paths, (pj, gj, _, _) = files
    out_json = tmp_path / "res.json"
    rc, out, _ = _run(capsys, "--pred", paths["pred_j"], "--gt", paths["gt_j"], *args, "--json", out_json)
    assert rc == 0
    res = json.loads(out_json.read_text())
    assert res["thresholds_mm"] == pytest.approx(np.linspace(0, max_mm, steps).tolist())
    assert "mpvpe_mm" not in res and "vertices" not in out
    ref = metrics.evaluate(pj.astype(np.float32), gj.astype(np.float32), auc_max_mm=max_mm, auc_steps=steps)
    assert res["auc_rel"] == pytest.approx(ref["auc_rel"])


def test_any_vertex_count(tmp_path, rng, capsys):
    gj, gv = _hands(rng, 3), _hands(rng, 3, 50)
    np.savez(tmp_path / "p.npz", joints=gj, vertices=gv + 0.001)
    np.savez(tmp_path / "g.npz", joints=gj, vertices=gv)
    out_json = tmp_path / "r.json"
    rc, _, _ = _run(capsys, "--pred", tmp_path / "p.npz", "--gt", tmp_path / "g.npz", "--json", out_json)
    assert rc == 0
    res = json.loads(out_json.read_text())
    assert res["mpvpe_mm"] == pytest.approx(1000 * np.sqrt(3e-6))
    assert res["mpvpe_rel_mm"] == pytest.approx(res["mpvpe_mm"])  # joints exact, so the root is


# ------------------------------------------------------------------------------------------------
# Bad input: exit 2, one line naming the file and the problem, no traceback


def _bad(tmp_path, rng, case):
    """Write the files for a bad-input ``case``; return (argv, text the message must contain)."""
    g = _hands(rng, 4)
    gt = tmp_path / "gt.npz"
    pred = tmp_path / "pred.npz"
    np.savez(gt, joints=g)
    np.savez(pred, joints=g + 0.001)
    argv = ["--pred", pred, "--gt", gt]
    if case == "missing pred":
        pred.unlink()
        return argv, [str(pred), "not found"]
    if case == "missing gt":
        gt.unlink()
        return argv, [str(gt), "not found"]
    if case == "wrong key":
        np.savez(pred, keypoints=g)
        return argv, [str(pred), "missing key(s) joints", "keypoints"]
    if case == "not an npz":
        pred.write_text("hello")
        return argv, [str(pred), "not a readable .npz"]
    if case == "object array":
        np.savez(pred, joints=np.array([g[0], None], dtype=object))
        return argv, [str(pred), "pickle"]
    if case == "joints 20":
        np.savez(pred, joints=g[:, :20])
        return argv, [str(pred), "'joints' must have shape (N, 21, 3)", "(4, 20, 3)"]
    if case == "joints 2d":
        np.savez(gt, joints=g[..., :2])
        return argv, [str(gt), "'joints' must have shape (N, 21, 3)"]
    if case == "string joints":
        np.savez(gt, joints=np.array(["a", "b"]))
        return argv, [str(gt), "numeric"]
    if case == "nan":
        bad = g.copy()
        bad[1, 2, 0] = np.nan
        np.savez(pred, joints=bad)
        return argv, [str(pred), "'joints' has 1 NaN"]
    if case == "inf vertices":
        v = _hands(rng, 4, 778)
        v[0, 0, 0] = np.inf
        np.savez(pred, joints=g, vertices=v)
        np.savez(gt, joints=g, vertices=v)
        return argv, [str(pred), "'vertices' has 1 infinite"]
    if case == "vertices shape":
        np.savez(pred, joints=g, vertices=_hands(rng, 4, 778)[..., 0])
        np.savez(gt, joints=g, vertices=_hands(rng, 4, 778)[..., 0])
        return argv, [str(pred), "'vertices' must have shape (N, N, 3)"]
    if case == "vertices N inside one file":
        np.savez(gt, joints=g, vertices=_hands(rng, 3, 778))
        return argv, [str(gt), "'vertices' has 3 samples but 'joints' has 4"]
    if case == "mismatched N":
        np.savez(gt, joints=_hands(rng, 5))
        return argv, [str(pred), "4 samples", str(gt), "5"]
    if case == "vertices only in gt":
        np.savez(gt, joints=g, vertices=_hands(rng, 4, 778))
        return argv, [f"{pred}: has no 'vertices' but {gt} has"]
    if case == "vertices only in pred":
        np.savez(pred, joints=g, vertices=_hands(rng, 4, 778))
        return argv, [f"{gt}: has no 'vertices' but {pred} has"]
    if case == "vertex count":
        np.savez(pred, joints=g, vertices=_hands(rng, 4, 778))
        np.savez(gt, joints=g, vertices=_hands(rng, 4, 700))
        return argv, [str(pred), "(4, 778, 3)", str(gt), "(4, 700, 3)"]
    if case == "no samples":
        np.savez(pred, joints=np.zeros((0, 21, 3)))
        np.savez(gt, joints=np.zeros((0, 21, 3)))
        return argv, [str(pred), "no samples"]
    if case == "protocol and max":
        return [*argv, "--protocol", "ho3d", "--auc-max-mm", "50"], ["not both"]
    if case == "protocol and steps":
        return [*argv, "--protocol", "dexycb", "--auc-steps", "20"], ["not both"]
    if case == "one step":
        return [*argv, "--auc-steps", "1"], ["at least 2 steps"]
    if case == "negative range":
        return [*argv, "--auc-max-mm", "-5"], ["max > min"]
    if case == "json unwritable":
        return [*argv, "--json", tmp_path / "no" / "such" / "dir.json"], ["dir.json", "cannot write JSON"]
    raise AssertionError(case)


BAD_CASES = [
    "missing pred", "missing gt", "wrong key", "not an npz", "object array", "joints 20", "joints 2d",
    "string joints", "nan", "inf vertices", "vertices shape", "vertices N inside one file", "mismatched N",
    "vertices only in gt", "vertices only in pred", "vertex count", "no samples", "protocol and max",
    "protocol and steps", "one step", "negative range", "json unwritable",
]  # fmt: skip


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input(tmp_path, rng, capsys, case):
    argv, must_contain = _bad(tmp_path, rng, case)
    rc, out, err = _run(capsys, *argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("handmvnet metrics: error: ")
    for text in must_contain:
        assert text in lines[0], (text, lines[0])
    assert "Traceback" not in err + out


def test_bad_input_in_a_subprocess(tmp_path, rng):
    argv, must_contain = _bad(tmp_path, rng, "nan")
    proc = subprocess.run([sys.executable, "-m", "handmvnet", "metrics", *map(str, argv)],
                          capture_output=True, text=True, timeout=120, cwd=Path(tmp_path))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and must_contain[0] in proc.stderr


def test_unknown_protocol_is_a_usage_error(files, capsys):
    paths, _ = files
    with pytest.raises(SystemExit) as e:
        main(["metrics", "--pred", str(paths["pred"]), "--gt", str(paths["gt"]), "--protocol", "freihand"])
    assert e.value.code == 2
    assert "invalid choice: 'freihand'" in capsys.readouterr().err
