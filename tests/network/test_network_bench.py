"""Inference preparation (BN folding, channels-last, bf16) and the ``bench`` command on tiny models."""

from __future__ import annotations

import copy
import json

import torch

import handmvnet
from handmvnet import cli
from handmvnet.network.flops import count_flops, example_inputs
from handmvnet.network.optimize import fuse_batchnorm, prepare_for_inference


def _randomised(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    model = handmvnet.build_model(name).eval()
    for m in model.modules():  # non-trivial BN statistics, so that folding them is visible
        if isinstance(m, torch.nn.BatchNorm2d):
            torch.nn.init.uniform_(m.weight, 0.5, 1.5)
            torch.nn.init.normal_(m.running_mean, 0.0, 0.1)
            torch.nn.init.uniform_(m.running_var, 0.5, 1.5)
    return model


def test_fused_model_computes_the_same():
    model = _randomised("cpu_tiny")
    n_bn = sum(type(m) is torch.nn.BatchNorm2d for m in model.modules())
    inp = example_inputs(model, 3, batch=2)
    with torch.no_grad():
        want = model(**inp)
    fused = copy.deepcopy(model)
    assert fuse_batchnorm(fused) == n_bn
    assert not any(type(m) is torch.nn.BatchNorm2d for m in fused.modules())
    fast = prepare_for_inference(copy.deepcopy(model), channels_last=True)
    with torch.inference_mode():
        a, b = fused(**inp), fast(**inp)
    for got in (a, b):
        assert torch.allclose(got.joints, want.joints, atol=1e-5)
        assert torch.allclose(got.heatmaps, want.heatmaps, atol=1e-4)


def test_bf16_model_is_close():
    model = _randomised("cpu_tiny")
    inp = example_inputs(model, 2)
    with torch.no_grad():
        want = model(**inp)
    fast = prepare_for_inference(copy.deepcopy(model), dtype=torch.bfloat16)
    with torch.inference_mode():
        got = fast(**{**inp, "images": inp["images"].bfloat16()})
    assert got.joints.dtype == torch.float32
    # bf16 keeps ~3 significant digits; through the whole network a few per cent of the output scale
    assert (got.joints - want.joints).abs().max() < 0.1 * want.joints.abs().max() + 1e-3


def test_flops_scale_with_views():
    model = handmvnet.build_model("cpu_tiny").eval()
    f2 = count_flops(model, example_inputs(model, 2))
    f4 = count_flops(model, example_inputs(model, 4))
    assert f2["backbone"] * 2 == f4["backbone"]
    assert 1.9 < f4["total"] / f2["total"] < 2.1
    assert f2["total"] > sum(v for k, v in f2.items() if k not in ("total",)) * 0.99


def test_bench_command_json(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = cli.main(
        [
            "bench",
            "--preset",
            "cpu_tiny",
            "--views",
            "2",
            "--batch",
            "1",
            "--device",
            "cpu",
            "--dtype",
            "fp32",
            "--threads",
            "2",
            "--iters",
            "2",
            "--warmup",
            "1",
            "--matmul-size",
            "256",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    for key in (
        "forward_ms_median",
        "params",
        "gflop_per_sample",
        "achieved_gflops",
        "matmul_gflops",
        "fraction_of_matmul",
    ):
        assert res[key] > 0, key
    assert res["params"] == handmvnet.build_model("cpu_tiny").num_parameters()
    assert abs(res["achieved_gflops"] / res["matmul_gflops"] - res["fraction_of_matmul"]) < 1e-9
    assert "GFLOP/s" in capsys.readouterr().out
