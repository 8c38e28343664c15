"""Reference-checkpoint conversion: every tensor placed once, shapes checked, and the converted
``paper_reference`` model reproducing an independent re-implementation of the reference forward pass.

The fixtures/*.keys.tsv files list the reference code's state-dict layout (key, shape); fake
reference checkpoints are random tensors of those shapes.
"""

from __future__ import annotations

import ast
import functools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import handmvnet
from handmvnet import cli
from handmvnet.errors import InputError
from handmvnet.network.convert import convert_state_dict, map_reference_key

FIXTURES = Path(__file__).parent / "fixtures"


def read_layout(name: str) -> dict[str, tuple[int, ...]]:
    out = {}
    for line in (FIXTURES / f"{name}.keys.tsv").read_text().splitlines():
        key, shape = line.split("\t")
        out[key] = tuple(ast.literal_eval(shape))
    return out


@functools.cache
def fake_reference(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random, numerically tame tensors in the reference layout (cached: callers must not modify it)."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, shape in read_layout(name).items():
        leaf = key.rsplit(".", 1)[-1]
        if leaf == "num_batches_tracked":
            t = torch.tensor(1000, dtype=torch.long)
        elif leaf == "running_var":
            t = 0.5 + torch.rand(shape, generator=g)
        elif leaf == "running_mean":
            t = 0.1 * torch.randn(shape, generator=g)
        elif leaf == "weight" and len(shape) == 1:  # BN / LN scale
            t = 0.5 + torch.rand(shape, generator=g)
        elif leaf == "bias":
            t = 0.1 * torch.randn(shape, generator=g)
        elif "joints_gcn" in key:
            t = torch.randn(shape, generator=g) / math.sqrt(shape[2])
        else:
            fan_in = int(np.prod(shape[1:]))
            t = torch.randn(shape, generator=g) / math.sqrt(fan_in)
        sd[key] = t
    return sd


@functools.cache
def built(preset: str) -> torch.nn.Module:
    """One model per preset for the whole module (conversion only reads it)."""
    torch.manual_seed(0)
    return handmvnet.build_model(preset)


@pytest.fixture(scope="module")
def paper_pair():
    ref = fake_reference("DexYCB_HandMvNet")
    model = handmvnet.build_model("paper_reference").eval()
    model.load_state_dict(convert_state_dict(ref, model), strict=True)
    return ref, model


@pytest.mark.parametrize(
    "layout, preset",
    [
        ("DexYCB_HandMvNet", "paper_reference"),
        ("DexYCB_HandMvNet_wo_cam", "dexycb_handmvnet_wo_cam"),
        ("DexYCB_HandMvNet_HR", "dexycb_handmvnet_hr"),
    ],
)
def test_every_tensor_placed_once(layout, preset):
    ref = fake_reference(layout)
    model = built(preset)
    converted = convert_state_dict(ref, model)
    own = model.state_dict()
    assert set(converted) == set(own)
    targets = [map_reference_key(k) for k in ref]
    assert len(set(targets)) == len(ref) == len(own)  # a bijection
    for key, value in ref.items():
        got = converted[map_reference_key(key)]
        assert got.numel() == value.numel()
        assert torch.equal(got.flatten(), value.flatten()), key
    model.load_state_dict(converted, strict=True)


def test_conversion_errors():
    model = built("paper_reference")
    ref = fake_reference("DexYCB_HandMvNet")
    with pytest.raises(InputError, match="unknown reference key 'extra.weight'"):
        convert_state_dict({**ref, "extra.weight": torch.zeros(1)}, model)
    partial = {k: v for k, v in ref.items() if not k.startswith("joints_decoder.joints_gcn3")}
    with pytest.raises(InputError, match="lacks 2 tensors"):
        convert_state_dict(partial, model)
    with pytest.raises(InputError, match="shape"):  # a w/o-camera checkpoint into the with-camera preset
        convert_state_dict(fake_reference("DexYCB_HandMvNet_wo_cam"), model)
    with pytest.raises(InputError, match="wrong preset"):  # an HRNet checkpoint into the ResNet preset
        convert_state_dict(fake_reference("DexYCB_HandMvNet_HR"), model)


# ---- an independent re-implementation of the reference forward pass (PAPER §2) ---------------------


def ref_bn(x, sd, p):
    return F.batch_norm(
        x,
        sd[p + ".running_mean"],
        sd[p + ".running_var"],
        sd[p + ".weight"],
        sd[p + ".bias"],
        training=False,
        eps=1e-5,
    )


def ref_backbone(sd, x):
    """torchvision's ResNet50 with layer3 at stride 1 (not timm: a second implementation)."""
    import torchvision

    net = torchvision.models.resnet50(weights=None)
    net.layer3[0].conv2.stride = (1, 1)
    net.layer3[0].downsample[0].stride = (1, 1)
    del net.layer4, net.fc
    missing, unexpected = net.load_state_dict(
        {k[9:]: v for k, v in sd.items() if k.startswith("backbone.")}, strict=False
    )
    assert not missing and not unexpected
    net.eval()
    x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
    return net.layer3(net.layer2(net.layer1(x)))


def ref_attention_layer(sd, p, q_in, kv_in):
    def lin(x, name, bias=True):
        return x @ sd[f"{p}.{name}.weight"].T + (sd[f"{p}.{name}.bias"] if bias else 0)

    def ln(x, name):
        return F.layer_norm(x, x.shape[-1:], sd[f"{p}.{name}.weight"], sd[f"{p}.{name}.bias"])

    b, nq, _ = q_in.shape
    q = lin(q_in, "to_q", False).view(b, nq, 8, 128)
    k = lin(kv_in, "to_k", False).view(b, -1, 8, 128)
    v = lin(kv_in, "to_v", False).view(b, -1, 8, 128)
    att = torch.softmax(torch.einsum("bqhd,bkhd->bhqk", q, k) * 128**-0.5, -1)
    o = lin(torch.einsum("bhqk,bkhd->bqhd", att, v).reshape(b, nq, 1024), "to_out")
    x = ln(o + q_in, "norm1")
    f = F.gelu(lin(ln(x, "ff.net.0"), "ff.net.1"))
    return ln(lin(f, "ff.net.4") + x, "norm2")


def ref_forward(sd, images, boxes, k):
    """Reference forward, 1 sample: images (V, 3, 256, 256), boxes (V, 4), k (V, 3, 3) → (21, 3), cells."""
    v = images.shape[0]
    feat = ref_backbone(sd, images)  # (V, 1024, 32, 32)
    h = F.relu(ref_bn(F.conv2d(feat, sd["pose_net.0.weight"], sd["pose_net.0.bias"]), sd, "pose_net.1"))
    logits = F.conv2d(h, sd["pose_net.3.weight"], sd["pose_net.3.bias"])  # (V, 21, 32, 32)
    prob = torch.softmax(logits.flatten(2) * 1000, -1)
    idx = torch.arange(32 * 32, dtype=torch.float32)
    cells = torch.stack([(prob * (idx % 32)).sum(-1), (prob * (idx // 32)).sum(-1)], -1)  # (V, 21, 2)
    s = F.relu(
        ref_bn(
            F.conv2d(feat, sd["sample_nets.0.conv.0.weight"], sd["sample_nets.0.conv.0.bias"]),
            sd,
            "sample_nets.0.conv.1",
        )
    )
    grid = (cells / 31 * 2 - 1)[:, :, None, :]
    sampled = F.grid_sample(s, grid, align_corners=True)[..., 0].transpose(1, 2)  # (V, 21, 512)
    pe_crop = []
    for (x0, y0, x1, y1), kk in zip(boxes.tolist(), k):
        fx, fy, cx, cy = float(kk[0, 0]), float(kk[1, 1]), float(kk[0, 2]), float(kk[1, 2])
        pts = [(x0, y0), (x1, y0), (x0, y1), (x1, y1), ((x0 + x1) / 2, (y0 + y1) / 2)]
        pe_crop.append([a for x, y in pts for a in (math.atan((x - cx) / fx), math.atan((y - cy) / fy))])
    pe_crop = torch.tensor(pe_crop)[:, None, :].expand(v, 21, 10)
    tokens = torch.cat([sampled, cells, pe_crop], -1).reshape(1, v * 21, 524)
    d = 524
    pe = torch.zeros(v * 21, d)
    for t in range(v * 21):
        for i in range(d // 2):
            pe[t, 2 * i] = math.sin(t / 10000 ** (2 * i / d))
            pe[t, 2 * i + 1] = math.cos(t / 10000 ** (2 * i / d))
    x = tokens + pe
    p = "joints_late_fusion.attn_fusion"
    for layer in (0, 1):
        x = ref_attention_layer(sd, f"{p}.{layer}", x, x)
    x = ref_attention_layer(sd, f"{p}.2", x[:, :21], x[:, 21:])
    for layer in (3, 4):
        x = ref_attention_layer(sd, f"{p}.{layer}", x, x)
    a = np.zeros((21, 21))
    parents = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
    for c, par in enumerate(parents):
        if par >= 0:
            a[c, par] = a[par, c] = 1
    a += np.eye(21)
    lap = torch.tensor(np.eye(21) - a / a.sum(1, keepdims=True), dtype=torch.float32)
    terms = [torch.eye(21), lap, 2 * lap @ lap - torch.eye(21)]
    x = x[0]
    for n in (1, 2, 3):
        w, b = sd[f"joints_decoder.joints_gcn{n}.weight"], sd[f"joints_decoder.joints_gcn{n}.bias"]
        x = sum(terms[i] @ x @ w[i, 0] for i in range(3)) + b[0, 0]
        if n < 3:
            x = F.leaky_relu(x)
    return x, cells


def test_converted_model_reproduces_reference_forward(paper_pair):
    ref, model = paper_pair
    g = torch.Generator().manual_seed(7)
    v = 2
    images = torch.randn(1, v, 3, 256, 256, generator=g)
    boxes = torch.tensor([[[150.0, 100.0, 350.0, 300.0], [220.0, 60.0, 400.0, 240.0]]])
    k = torch.tensor([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]]).expand(1, v, 3, 3)
    with torch.no_grad():
        out = model(images, boxes, k)
        want_joints, want_cells = ref_forward(ref, images[0], boxes[0], k[0])
    assert torch.allclose(out.joints_2d_hm[0], want_cells, atol=1e-3)
    # our 2D output in crop pixels: cell k is pixel 8k + 3.5 (the reference decodes 8k: its defect 2)
    assert torch.allclose(out.joints_2d[0], want_cells * 8 + 3.5, atol=1e-2)
    scale = want_joints.abs().max()
    assert torch.allclose(out.joints[0], want_joints, atol=1e-4 * float(scale) + 1e-5)


def _fake_ckpt(path: Path, name: str = "DexYCB_HandMvNet") -> None:
    torch.save(
        {
            "epoch": 3,
            "global_step": 10,
            "state_dict": fake_reference(name),
            "hyper_parameters": {
                "train_params": {"lr": 1e-4},
                "model_params": {"backbone": "resnet50"},
                "data_params": {"num_views": 8},
            },
        },
        path,
    )


def test_convert_reference_cli(tmp_path, capsys):
    src, dst = tmp_path / "ref.ckpt", tmp_path / "ours.ckpt"
    _fake_ckpt(src)
    assert cli.main(["convert-reference", str(src), "--preset", "paper_reference", "--out", str(dst)]) == 0
    assert "21,482,040" in capsys.readouterr().out
    model = handmvnet.load_model(dst)
    assert model.config.head.reference_x1000
    ref = torch.load(src, weights_only=True)["state_dict"]
    assert torch.equal(
        model.state_dict()["decoder.convs.2.weight"], ref["joints_decoder.joints_gcn3.weight"][:, 0]
    )
    # loading a reference checkpoint directly gives a pointer to the converter
    with pytest.raises(InputError, match="convert-reference"):
        handmvnet.load_model(src)


class _Opaque:
    pass


def test_convert_reference_cli_errors(tmp_path, capsys):
    dst = tmp_path / "o.ckpt"
    src = tmp_path / "ref.ckpt"
    _fake_ckpt(src, "DexYCB_HandMvNet_wo_cam")
    assert cli.main(["convert-reference", str(src), "--preset", "paper_reference", "--out", str(dst)]) == 2
    err = capsys.readouterr().err
    assert "ref.ckpt" in err and "shape" in err and "Traceback" not in err
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": _Opaque()}, evil)
    assert cli.main(["convert-reference", str(evil), "--preset", "paper_reference", "--out", str(dst)]) == 2
    assert "weights_only" in capsys.readouterr().err
    assert not dst.exists()
