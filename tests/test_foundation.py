"""Foundation modules: errors, io, safe_pickle, config, skeleton, cli."""

from __future__ import annotations

import dataclasses
import os
import pickle
import sys
import types
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from handmvnet import __version__, config, safe_pickle, skeleton
from handmvnet.cli import main
from handmvnet.errors import ConfigError, HandMvNetError, InputError, UnsafePickleError
from handmvnet.io import check_points, load_npz

# ------------------------------------------------------------------------------------------------
# errors


def test_input_error_message_names_the_file():
    e = InputError("bad thing", "dir/f.npz")
    assert str(e) == "dir/f.npz: bad thing" and e.path == Path("dir/f.npz") and e.reason == "bad thing"
    assert str(InputError("no file")) == "no file" and InputError("x").path is None
    assert isinstance(ConfigError("x"), (InputError, ValueError, HandMvNetError))
    assert isinstance(UnsafePickleError("x"), InputError)


# ------------------------------------------------------------------------------------------------
# config


@dataclasses.dataclass
class Inner:
    width: int = 8
    act: Literal["relu", "gelu"] = "relu"


@dataclasses.dataclass
class Outer:
    name: str
    lr: float = 1e-3
    flag: bool = False
    inner: Inner = dataclasses.field(default_factory=Inner)
    crop: tuple[int, int] = (256, 256)
    scales: tuple[float, ...] = (1.0,)
    layers: list[int] = dataclasses.field(default_factory=list)
    ckpt: Path | None = None
    extra: int | None = None


def test_from_dict_builds_nested_typed_config():
    cfg = config.from_dict(Outer, {
        "name": "a", "lr": 1, "flag": True, "inner": {"width": 4, "act": "gelu"}, "crop": [128, 96],
        "scales": [1, 0.5], "layers": [1, 2], "ckpt": "w/model.pt", "extra": None,
    })  # fmt: skip
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float)
    assert cfg.inner == Inner(4, "gelu")
    assert cfg.crop == (128, 96) and isinstance(cfg.crop, tuple)
    assert cfg.scales == (1.0, 0.5) and isinstance(cfg.scales, tuple)
    assert cfg.layers == [1, 2] and cfg.ckpt == Path("w/model.pt") and cfg.extra is None
    assert config.from_dict(Outer, {"name": "b", "extra": 3}).extra == 3
    assert config.from_dict(Outer, {"name": "b"}).inner == Inner()  # defaults kept
    assert config.from_dict(Outer, config.to_dict(cfg)) == cfg  # round trip through plain data
    assert config.to_dict(cfg)["ckpt"] == "w/model.pt"


@pytest.mark.parametrize(("data", "match"), [
    ({"name": "a", "bogus": 1}, "unknown key 'bogus'"),
    ({"name": "a", "inner": {"widht": 3}}, "unknown key 'inner.widht'"),
    ({"lr": 0.1}, "missing key 'name'"),
    ({"name": 3}, "'name' must be a string"),
    ({"name": "a", "lr": "fast"}, "'lr' must be a number"),
    ({"name": "a", "lr": True}, "'lr' must be a number"),
    ({"name": "a", "flag": "yes"}, "'flag' must be true or false"),
    ({"name": "a", "inner": {"width": 2.5}}, "'inner.width' must be an integer"),
    ({"name": "a", "inner": 3}, "'inner' must be a mapping"),
    ({"name": "a", "inner": {"act": "tanh"}}, "'inner.act' must be one of 'relu', 'gelu', got 'tanh'"),
    ({"name": "a", "crop": [1, 2, 3]}, "'crop' must have 2 items, got 3"),
    ({"name": "a", "crop": 5}, "'crop' must be a list"),
    ({"name": "a", "scales": [1, "x"]}, r"'scales\[1\]' must be a number"),
    ({"name": "a", "extra": "three"}, "'extra' must be an integer"),
    ({"name": "a", "ckpt": 5}, "'ckpt' must be a path"),
])  # fmt: skip
def test_from_dict_errors(data, match):
    with pytest.raises(ConfigError, match=match):
        config.from_dict(Outer, data, source="cfg.yaml")
    with pytest.raises(ConfigError, match="^cfg.yaml: "):
        config.from_dict(Outer, data, source="cfg.yaml")


@dataclasses.dataclass
class WithTunedDefault:
    inner: Inner = dataclasses.field(default_factory=lambda: Inner(width=16))


def test_a_partial_section_overrides_the_fields_own_default():
    # keys not given keep the field's default (width 16), not the section class's (width 8)
    assert config.from_dict(WithTunedDefault, {"inner": {"act": "gelu"}}).inner == Inner(16, "gelu")
    assert config.from_dict(WithTunedDefault, {}).inner == Inner(16, "relu")
    with pytest.raises(ConfigError, match="unknown key 'inner.depth'"):
        config.from_dict(WithTunedDefault, {"inner": {"depth": 2}})


def test_from_dict_top_level_must_be_a_mapping():
    with pytest.raises(ConfigError, match="must be a mapping"):
        config.from_dict(Outer, [1, 2])  # type: ignore[arg-type]


def test_apply_overrides():
    data = {"name": "a", "inner": {"width": 8}}
    config.apply_overrides(data, ["inner.width=16", "lr=0.01", "crop=[64, 64]", "inner.act=gelu",
                                  "new.section.value=true", "name=x=y"])
    assert data["inner"] == {"width": 16, "act": "gelu"}
    assert data["lr"] == 0.01 and data["crop"] == [64, 64]
    assert data["new"] == {"section": {"value": True}}
    assert data["name"] == "x=y"  # split on the first '=' only
    with pytest.raises(ConfigError, match="key=value"):
        config.apply_overrides(data, ["inner.width"])
    with pytest.raises(ConfigError, match="'lr' is not a section"):
        config.apply_overrides(data, ["lr.x=1"])
    # an override that lands on an unknown key is caught when the config is built
    with pytest.raises(ConfigError, match="unknown key 'inner.depth'"):
        config.from_dict(Outer, config.apply_overrides({"name": "a"}, ["inner.depth=3"]))


def test_load_yaml(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("name: a\ninner:\n  width: 3\n")
    assert config.load_yaml(good) == {"name": "a", "inner": {"width": 3}}
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert config.load_yaml(empty) == {}
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n  width: : 3\n")
    with pytest.raises(ConfigError, match=f"^{bad}: invalid YAML") as e:
        config.load_yaml(bad)
    assert "\n" not in str(e.value)
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        config.load_yaml(top)
    with pytest.raises(ConfigError, match=f"^{tmp_path / 'missing.yaml'}: cannot read config"):
        config.load_yaml(tmp_path / "missing.yaml")


# ------------------------------------------------------------------------------------------------
# safe_pickle


class _System:
    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


class _Exec:
    def __init__(self, target: Path):
        self.target = target

    def __reduce__(self):
        return (exec, (f"open({str(self.target)!r}, 'w').close()",))


@pytest.mark.parametrize("payload", [_System, _Exec])
@pytest.mark.parametrize("protocol", [2, 4])
def test_malicious_pickle_is_refused_before_it_runs(tmp_path, payload, protocol):
    target = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"a": np.zeros(3), "b": payload(target)}, protocol=protocol))
    with pytest.raises(UnsafePickleError, match=f"^{path}: refused to load '(posix|os|builtins)\\.") as e:
        safe_pickle.load(path)
    assert "not an allowed type" in str(e.value)
    assert not target.exists()
    with pytest.raises(UnsafePickleError):
        safe_pickle.loads(path.read_bytes(), stubs=[("numpy", "zeros")])
    assert not target.exists()


@pytest.mark.parametrize("payload", [_System, _Exec])
@pytest.mark.parametrize("protocol", [2, 4])
def test_the_malicious_payload_is_real(tmp_path, payload, protocol):
    # the very bytes the refusal test feeds safe_pickle (every payload, every protocol) do create the
    # file when unpickled without restriction: each refusal above can fail
    target = tmp_path / "pwned"
    data = pickle.dumps({"a": np.zeros(3), "b": payload(target)}, protocol=protocol)
    assert not target.exists()
    pickle.loads(data)  # noqa: S301 (deliberately unsafe, on our own bytes)
    assert target.exists()


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_arrays_load(tmp_path, protocol):
    rng = np.random.default_rng(1)
    data = {
        "f32": rng.normal(size=(778, 3)).astype(np.float32),
        "f64_fortran": np.asfortranarray(rng.normal(size=(4, 5))),
        "i64": np.arange(12, dtype=np.int64).reshape(3, 4),
        "u8": np.array([1, 2, 255], dtype=np.uint8),
        "scalar": np.float64(2.5),
        "nested": [np.eye(3), (np.ones(2, dtype=np.int32), "text")],
        "set": {1, 2},
    }
    path = tmp_path / "arrays.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    out = safe_pickle.load(path)
    for k in ("f32", "f64_fortran", "i64", "u8"):
        np.testing.assert_array_equal(out[k], data[k])
        assert out[k].dtype == data[k].dtype
    assert out["scalar"] == 2.5 and out["set"] == {1, 2}
    np.testing.assert_array_equal(out["nested"][0], np.eye(3))
    assert out["nested"][1][1] == "text" and out["nested"][1][0].dtype == np.int32


def test_stubs_record_state_and_allow_adds_globals(tmp_path):
    mod = types.ModuleType("fakechumpy_ch")

    class Ch:
        def __init__(self, x):
            self.x = x

    Ch.__module__ = "fakechumpy_ch"
    Ch.__qualname__ = "Ch"
    mod.Ch = Ch
    sys.modules["fakechumpy_ch"] = mod
    try:
        data = pickle.dumps({"weights": Ch(np.arange(4.0))}, protocol=2)
    finally:
        del sys.modules["fakechumpy_ch"]
    with pytest.raises(UnsafePickleError, match="'fakechumpy_ch.Ch'"):
        safe_pickle.loads(data)
    out = safe_pickle.loads(data, stubs=[("fakechumpy_ch", "Ch")])
    stub = out["weights"]
    assert not isinstance(stub, Ch) and "fakechumpy_ch.Ch stub" in repr(stub)
    np.testing.assert_array_equal(stub.state["x"], np.arange(4.0))

    from collections import Counter

    raw = pickle.dumps(Counter("aab"), protocol=4)
    with pytest.raises(UnsafePickleError):
        safe_pickle.loads(raw)
    assert safe_pickle.loads(raw, allow=[("collections", "Counter")]) == Counter("aab")


def test_corrupt_and_missing_pickles(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(np.arange(100.0), protocol=4)[:-20])
    with pytest.raises(InputError, match=f"^{path}: not a readable pickle"):
        safe_pickle.load(path)
    with pytest.raises(InputError, match="cannot read file"):
        safe_pickle.load(tmp_path / "missing.pkl")


# ------------------------------------------------------------------------------------------------
# io


def test_load_npz(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, joints=np.zeros((2, 21, 3)), extra=np.ones(2))
    out = load_npz(path, required=["joints"], optional=["vertices", "extra"])
    assert set(out) == {"joints", "extra"} and out["joints"].shape == (2, 21, 3)
    with pytest.raises(InputError, match=r"missing key\(s\) vertices \(has: extra, joints\)"):
        load_npz(path, required=["vertices"])
    with pytest.raises(InputError, match=f"^{tmp_path / 'nope.npz'}: file not found"):
        load_npz(tmp_path / "nope.npz")
    obj = tmp_path / "obj.npz"
    np.savez(obj, joints=np.array([np.zeros(3), "x"], dtype=object))
    with pytest.raises(InputError, match=f"^{obj}: 'joints' is an object array"):
        load_npz(obj, required=["joints"])
    for name, content in (("text.npz", b"not an archive"), ("pickle.npz", pickle.dumps([1, 2]))):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(InputError, match="not a readable .npz"):
            load_npz(tmp_path / name)
    npy = tmp_path / "array.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros(3))  # an .npy under an .npz name
    with pytest.raises(InputError, match="not a readable .npz"):
        load_npz(npy)


def test_check_points():
    a = np.zeros((4, 21, 3), dtype=np.float32)
    out = check_points(a, "joints", "f.npz", (None, 21, 3))
    assert out.dtype == np.float64
    with pytest.raises(InputError, match=r"^f.npz: 'joints' must have shape \(N, 21, 3\), got \(4, 21, 2\)"):
        check_points(a[..., :2], "joints", "f.npz", (None, 21, 3))
    with pytest.raises(InputError, match="must have shape"):
        check_points(a[0], "joints", "f.npz", (None, 21, 3))
    with pytest.raises(InputError, match="numeric"):
        check_points(np.array(["a"]), "joints", "f.npz", (None,))
    b = a.copy()
    b[0, 0, 0] = np.nan
    b[1, 0, 0] = np.nan
    with pytest.raises(InputError, match="'joints' has 2 NaN value"):
        check_points(b, "joints", "f.npz", (None, 21, 3))
    assert np.isnan(check_points(b, "joints", None, (None, 21, 3), allow_nan=True)).sum() == 2
    b[2, 0, 0] = -np.inf
    with pytest.raises(InputError, match="infinite"):
        check_points(b, "joints", "f.npz", (None, 21, 3), allow_nan=True)


# ------------------------------------------------------------------------------------------------
# skeleton

# Orders written out from the datasets' documentation, independently of the maps under test.
_MANO21 = ["wrist"] + [f"{f}_{p}" for f in ("thumb", "index", "middle", "ring", "little")
                       for p in ("mcp", "pip", "dip", "tip")]
_HO3D = (["wrist"] + [f"{f}_{p}" for f in ("index", "middle", "little", "ring", "thumb")
                      for p in ("mcp", "pip", "dip")]
         + [f"{f}_tip" for f in ("thumb", "index", "middle", "ring", "little")])
_MVHAND = ["wrist"] + [f"{f}_{p}" for f in ("index", "middle", "ring", "little", "thumb")
                       for p in ("mcp", "pip", "dip", "tip")]


def test_joint_names_and_fingers():
    assert list(skeleton.JOINT_NAMES) == _MANO21 and skeleton.NUM_JOINTS == 21
    for name, chain in zip(skeleton.FINGER_NAMES, skeleton.FINGERS):
        want = [f"{name}_{p}" for p in ("mcp", "pip", "dip", "tip")]
        assert [skeleton.JOINT_NAMES[j] for j in chain] == want
    assert skeleton.TIPS == tuple(c[-1] for c in skeleton.FINGERS)
    assert skeleton.MCPS == tuple(c[0] for c in skeleton.FINGERS)
    assert skeleton.JOINT_NAMES[skeleton.MIDDLE_MCP] == "middle_mcp" and skeleton.WRIST == 0


def test_bones_form_a_tree():
    parents = skeleton.PARENTS
    assert len(skeleton.BONES) == 20 and len(set(skeleton.BONES)) == 20
    assert parents[0] == -1 and all(0 <= parents[j] < j for j in range(1, 21))
    for j in range(21):  # every joint reaches the wrist
        seen = 0
        while j != 0:
            j, seen = parents[j], seen + 1
            assert seen <= 4
    for chain in skeleton.FINGER_CHAINS:
        assert chain[0] == 0 and all(parents[c] == p for p, c in zip(chain[:-1], chain[1:]))
    adj = skeleton.adjacency()
    assert adj.sum() == 40 and np.array_equal(adj, adj.T) and np.trace(adj) == 0
    assert np.trace(skeleton.adjacency(self_loops=True)) == 21
    assert (adj.sum(1) == 1).sum() == 5  # the five tips are the leaves
    assert adj[0].sum() == 5


@pytest.mark.parametrize(("mapping", "names"), [
    (skeleton.HO3D_TO_MANO21, _HO3D),
    (skeleton.MVHAND_TO_MANO21, _MVHAND),
    (skeleton.DEXYCB_TO_MANO21, _MANO21),
])  # fmt: skip
def test_dataset_maps(mapping, names):
    assert sorted(mapping) == list(range(21))  # a permutation
    assert [names[i] for i in mapping] == _MANO21


def test_ho3d_thumb_lands_where_mano21_expects(rng):
    # a synthetic hand in HO3D order: the thumb joints are the only ones with x < 0
    ho3d = rng.uniform(0.01, 0.1, size=(2, 21, 3))
    thumb_ho3d = [13, 14, 15, 16]  # MCP, PIP, DIP, tip in HO3D order
    ho3d[:, thumb_ho3d, 0] = -np.array([1.0, 2.0, 3.0, 4.0])
    mano = skeleton.reorder(ho3d, skeleton.HO3D_TO_MANO21)
    assert mano.shape == (2, 21, 3)
    np.testing.assert_array_equal(mano[:, 1:5, 0], -np.array([[1.0, 2.0, 3.0, 4.0]] * 2))
    assert (mano[:, 5:, 0] > 0).all() and (mano[:, 0, 0] > 0).all()
    np.testing.assert_array_equal(mano[:, 0], ho3d[:, 0])


def test_mano16_tree_consistent_with_mano21():
    m = skeleton.MANO16_TO_MANO21
    assert len(m) == 16 and len(set(m)) == 16 and m[0] == 0
    assert set(m) == set(range(21)) - set(skeleton.TIPS)
    for i in range(1, 16):  # the MANO16 parent is the MANO21 parent of the same joint
        assert m[skeleton.MANO16_PARENTS[i]] == skeleton.PARENTS[m[i]]
    assert skeleton.MANO16_PARENTS[0] == -1
    inv = skeleton.MANO21_TO_MANO16
    assert all(inv[m[i]] == i for i in range(16))
    assert [j for j in range(21) if inv[j] == -1] == list(skeleton.TIPS)
    # MANO16 finger blocks: index, middle, little, ring, thumb
    order = [skeleton.JOINT_NAMES[m[1 + 3 * f]].split("_")[0] for f in range(5)]
    assert order == ["index", "middle", "little", "ring", "thumb"]


def test_bone_lengths_and_fingertip_verts():
    joints = np.zeros((3, 21, 3))
    for j in range(1, 21):
        joints[:, j] = joints[:, skeleton.PARENTS[j]] + np.array([0.0, 0.01 * j, 0.0])
    np.testing.assert_allclose(skeleton.bone_lengths(joints), np.tile(0.01 * np.arange(1, 21), (3, 1)))
    assert skeleton.MANO_FINGERTIP_VERTS == (745, 317, 444, 556, 673)


# ------------------------------------------------------------------------------------------------
# cli


def test_cli_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"handmvnet {__version__}"


def test_cli_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: handmvnet" in out and "metrics" in out


def test_cli_unknown_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["no-such-command"])
    assert e.value.code == 2
    assert "invalid choice: 'no-such-command'" in capsys.readouterr().err


def test_cli_without_command_prints_help(capsys):
    assert main([]) == 2
    assert "usage: handmvnet" in capsys.readouterr().out


def test_a_closed_output_pipe_ends_the_command_quietly(tmp_path):
    """``handmvnet ... | head``: once the reader is gone the command stops with 141 (128 + SIGPIPE),
    without a BrokenPipeError traceback (or the interpreter's "Exception ignored" at its last flush)."""
    import subprocess

    argv = [sys.executable, "-m", "handmvnet", "synth", "--out", str(tmp_path / "s"), "--rig", "mvhand",
            "--image-size", "32x24", "--samples", "1", "--quiet"]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader leaves before the command writes its summary
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err and "Exception ignored" not in err, err
    assert (tmp_path / "s" / "meta.json").is_file()  # the work itself was done


COMMANDS = ["bench", "convert-reference", "datasets", "datasets check", "eval", "infer", "mesh", "metrics",
            "rig", "rig show", "rig convert", "rig check", "synth", "train", "triangulate"]
#: Commands that can run for minutes: each takes --quiet.
LONG = ["synth", "train", "eval", "infer", "datasets check", "bench"]


def _help(capsys, command: str) -> str:
    with pytest.raises(SystemExit) as e:
        main([*command.split(), "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_help_has_a_description_and_an_example(capsys, command):
    out = _help(capsys, command)
    usage, _, rest = out.partition("\n\n")
    assert usage.startswith(f"usage: handmvnet {command}")
    description = rest.split("\n\n")[0]
    assert len(description.split()) >= 8, description  # a sentence, not just the one-line help
    assert "example" in out
    examples = out[out.rindex("example"):].splitlines()[1:]
    runs = [ln.strip() for ln in examples if ln.strip().startswith("handmvnet ")]
    assert runs and all(r.split()[1] == command.split()[0] for r in runs), runs
    assert max(len(ln) for ln in out.splitlines()) <= 110  # prose wrapped, examples kept short


@pytest.mark.parametrize("command", LONG)
def test_long_commands_take_quiet(capsys, command):
    assert "--quiet" in _help(capsys, command)


def test_help_formatter_wraps_prose_and_keeps_examples():
    from handmvnet.commands._help import HelpFormatter

    f = HelpFormatter("prog", width=40)
    text = ("one two three four five six seven eight nine ten eleven\n\n"
            "examples:\n  prog --a 1 --b 2 --c 3 --d 4 --e 5")
    out = f._fill_text(text, 40, "")
    assert out.splitlines()[:2] == ["one two three four five six seven eight", "nine ten eleven"]
    assert "  prog --a 1 --b 2 --c 3 --d 4 --e 5" in out.splitlines()


# ------------------------------------------------------------------------------------------------
# checkpoint files: what a file is and is not, in one complete line


def _checkpoint_cases(tmp_path):
    import torch

    marker = tmp_path / "payload-ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    good = tmp_path / "good.pt"
    torch.save({"state_dict": {"w": torch.ones(2)}}, good)
    unsafe = ("needs arbitrary unpickling (it asks for 'posix.system'): refused; handmvnet loads only "
              "tensors and plain containers (torch.load weights_only=True)")
    cases = {
        "unsafe.ckpt": unsafe,
        "notes.txt": "not a PyTorch checkpoint (neither a torch.save zip archive nor a legacy torch file)",
        "binary.bin": "not a PyTorch checkpoint (neither a torch.save zip archive nor a legacy torch file)",
        "plain.pkl": "not a PyTorch checkpoint (a plain pickle, not written by torch.save)",
        "arrays.npz": "not a PyTorch checkpoint (a zip archive without data.pkl, e.g. an .npz or .zip)",
        "cut.ckpt": "truncated or corrupt PyTorch checkpoint (a zip archive without its directory)",
        "empty.ckpt": "empty file, not a PyTorch checkpoint",
        "tensor.pt": "a PyTorch file holding a Tensor, not a checkpoint dict",
        "legacy_unsafe.pt": unsafe,
    }
    torch.save({"a": Payload()}, tmp_path / "unsafe.ckpt")
    torch.save({"a": Payload()}, tmp_path / "legacy_unsafe.pt", _use_new_zipfile_serialization=False)
    (tmp_path / "notes.txt").write_text("model: cpu_tiny\nthis is text\n")
    (tmp_path / "binary.bin").write_bytes(bytes(range(256)))
    (tmp_path / "plain.pkl").write_bytes(pickle.dumps({"a": 1}, protocol=4))
    np.savez(tmp_path / "arrays.npz", a=np.ones(3))
    (tmp_path / "cut.ckpt").write_bytes(good.read_bytes()[:120])
    (tmp_path / "empty.ckpt").write_bytes(b"")
    torch.save(torch.ones(2), tmp_path / "tensor.pt")
    return cases, marker


def test_checkpoint_read_errors_say_what_the_file_is(tmp_path):
    import torch

    from handmvnet.network.checkpoint import read_checkpoint

    cases, marker = _checkpoint_cases(tmp_path)
    for name, message in cases.items():
        with pytest.raises(InputError) as e:
            read_checkpoint(tmp_path / name)
        assert str(e.value) == f"{tmp_path / name}: {message}", name
    assert not marker.exists()  # no payload ran
    with pytest.raises(InputError, match="is a folder, not a checkpoint file"):
        read_checkpoint(tmp_path)
    with pytest.raises(InputError, match="checkpoint not found"):
        read_checkpoint(tmp_path / "missing.ckpt")
    legacy = tmp_path / "legacy.pt"
    torch.save({"w": torch.ones(2)}, legacy, _use_new_zipfile_serialization=False)
    assert torch.equal(read_checkpoint(legacy)["w"], torch.ones(2))  # old torch.save files still load


@pytest.mark.parametrize("name", ["unsafe.ckpt", "notes.txt", "arrays.npz", "cut.ckpt"])
def test_train_resume_from_a_bad_checkpoint_file_is_one_line(tmp_path, capsys, name):
    cases, marker = _checkpoint_cases(tmp_path)
    assert main(["train", "--resume", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"handmvnet train: error: {tmp_path / name}: {cases[name]}"]
    assert not marker.exists()
    assert not (tmp_path / "logs").exists() and not (tmp_path / "config.yaml").exists()


def test_safe_pickle_errors_are_complete_lines(tmp_path):
    zipped = tmp_path / "arrays.npz"
    np.savez(zipped, a=np.ones(2))
    with pytest.raises(InputError) as e:
        safe_pickle.load(zipped)
    assert str(e.value).startswith(f"{zipped}: not a readable pickle: a zip archive")
    assert str(e.value).endswith(")") and "\n" not in str(e.value)
    text = tmp_path / "notes.pkl"
    text.write_text("hello\n")
    with pytest.raises(InputError, match="not a readable pickle: not a pickle file"):
        safe_pickle.load(text)
    cut = tmp_path / "cut.pkl"
    cut.write_bytes(pickle.dumps(list(range(100)), protocol=2)[:-30])
    with pytest.raises(InputError, match="not a readable pickle: (it ends early|a corrupt pickle)"):
        safe_pickle.load(cut)


def test_load_yaml_refuses_binary_files(tmp_path):
    bad = tmp_path / "model.pt.yaml"
    bad.write_bytes(b"\x80\x02}q\x00." + bytes(range(128, 256)))
    with pytest.raises(ConfigError) as e:
        config.load_yaml(bad)
    assert str(e.value) == f"{bad}: not a YAML config: a binary file (byte 0 is not UTF-8 text)"
