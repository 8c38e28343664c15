"""Training's speed settings change how, not what: channels_last (NHWC) convolutions give the NCHW
losses and gradients and write checkpoints in the usual layout; AdamW's fused kernel is used unless a
gradient scaler (16-mixed) needs Lightning to unscale before clipping, and clipping with it is the same as
Lightning's."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.plugins.precision import MixedPrecision

from _resumefix import CONFIG
from _synthfix import TINY, make_synth
from handmvnet.training.config import TrainConfig
from handmvnet.training.datamodule import HandDataModule
from handmvnet.training.losses import compute_losses
from handmvnet.training.module import HandMvNetModule
from handmvnet.training.run import fit, prepare_run, resolve_model_config
from handmvnet.training.schedule import optimizer_and_schedule


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return make_synth(tmp_path_factory.mktemp("synth") / "ds", samples=8)


def _conv_weights(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p for p in module.parameters() if p.ndim == 4 and p.shape[-1] > 1]


def test_channels_last_gives_the_nchw_losses_and_gradients(synth, tmp_path):
    spec = prepare_run(CONFIG, [*TINY, f"data.root={synth}", "data.augment=false"], out=tmp_path)
    torch.manual_seed(0)
    cl = HandMvNetModule(spec.model_config, spec.cfg)
    spec.cfg.trainer.channels_last = False
    nchw = HandMvNetModule(spec.model_config, spec.cfg)
    nchw.load_state_dict(cl.state_dict())
    assert all(w.is_contiguous(memory_format=torch.channels_last) and not w.is_contiguous()
               for w in _conv_weights(cl.model))
    assert all(w.is_contiguous() for w in _conv_weights(nchw.model))
    dm = HandDataModule(spec.cfg.data, cl.model.input_spec, seed=0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    grads = []
    for m in (cl, nchw):
        m.train()
        torch.manual_seed(1)  # the same dropout draws in the fusion
        loss = compute_losses(m(batch), batch, m.loss_cfg)["loss"]
        loss.backward()
        grads.append((float(loss.detach()), {k: p.grad.clone() for k, p in m.named_parameters()}))
    (la, ga), (lb, gb) = grads
    assert la == pytest.approx(lb, rel=1e-4)
    # other kernels sum in another order: float32 round-off only, relative to the network's gradient
    # (a conv bias before a BatchNorm has a gradient of pure round-off, so not per tensor)
    scale = max(float(g.abs().max()) for g in gb.values())
    for k in ga:
        assert float((ga[k] - gb[k]).abs().max()) <= 1e-4 * scale, k
    flat = [torch.cat([g[k].flatten() for k in ga]) for g in (ga, gb)]
    assert float((flat[0] - flat[1]).norm()) <= 1e-4 * float(flat[1].norm())


def test_a_channels_last_run_writes_nchw_checkpoints_that_load(synth, tmp_path):
    spec = prepare_run(CONFIG, [*TINY, f"data.root={synth}", "trainer.max_steps=2", "data.batch_size=2"],
                       out=tmp_path)
    assert spec.cfg.trainer.channels_last
    trainer = fit(spec)
    assert _conv_weights(trainer.lightning_module.model)[0].is_contiguous(memory_format=torch.channels_last)
    ckpt = torch.load(spec.run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    bare = torch.load(spec.run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    for state in (ckpt["state_dict"], bare["state_dict"]):
        convs = [v for v in state.values() if v.ndim == 4 and v.shape[-1] > 1]
        assert convs and all(v.is_contiguous() for v in convs)
    from handmvnet.network.checkpoint import load_model

    net = load_model(spec.run_dir / "checkpoints" / "last.ckpt")
    live = trainer.lightning_module.model.state_dict()
    for k, v in net.state_dict().items():
        assert torch.equal(v, live[k].cpu()), k  # the same values, only laid out differently


def test_adamw_is_fused_except_under_a_gradient_scaler():
    cfg = TrainConfig(model="cpu_tiny")
    module = HandMvNetModule(resolve_model_config("cpu_tiny"), cfg)
    assert optimizer_and_schedule(module, cfg.optim, cfg.schedule)["optimizer"].defaults["fused"] is True
    cfg.optim.fused = False
    assert not optimizer_and_schedule(module, cfg.optim, cfg.schedule)["optimizer"].defaults["fused"]
    cfg.optim.fused = True
    scaler = MixedPrecision("16-mixed", "cpu", scaler=torch.amp.GradScaler("cpu"))
    module.trainer = pl.Trainer(accelerator="cpu", devices=1, plugins=[scaler], logger=False,
                                enable_checkpointing=False, enable_progress_bar=False)
    assert not optimizer_and_schedule(module, cfg.optim, cfg.schedule)["optimizer"].defaults["fused"]
    module.trainer = pl.Trainer(accelerator="cpu", devices=1, precision="bf16-mixed", logger=False,
                                enable_checkpointing=False, enable_progress_bar=False)
    assert optimizer_and_schedule(module, cfg.optim, cfg.schedule)["optimizer"].defaults["fused"] is True


def test_a_bf16_mixed_run_with_clipping_trains_with_fused_adamw(synth, tmp_path):
    """Lightning's mixed-precision plugin refuses to clip for any optimiser that unscales internally, even
    where nothing is scaled (bf16): the modules clip a fused AdamW's gradients themselves."""
    spec = prepare_run(CONFIG, [*TINY, f"data.root={synth}", "trainer.max_steps=2", "data.batch_size=2",
                                "trainer.precision=bf16-mixed", "trainer.gradient_clip_val=0.5"],
                       out=tmp_path)
    trainer = fit(spec)
    assert trainer.global_step == 2
    assert trainer.optimizers[0].defaults["fused"] is True


@pytest.mark.parametrize("algorithm", ["norm", "value"])
def test_fused_clipping_equals_lightnings_own(algorithm):
    grads = []
    for fused in (True, False):
        cfg = TrainConfig(model="cpu_tiny")
        cfg.optim.fused = fused
        torch.manual_seed(0)
        module = HandMvNetModule(resolve_model_config("cpu_tiny"), cfg)
        module.trainer = pl.Trainer(accelerator="cpu", devices=1, precision="32-true", logger=False,
                                    enable_checkpointing=False, enable_progress_bar=False)
        optimizer = optimizer_and_schedule(module, cfg.optim, cfg.schedule)["optimizer"]
        assert optimizer.defaults["fused"] is fused
        torch.manual_seed(1)
        for p in module.parameters():
            p.grad = torch.randn_like(p) * 0.05
        module.configure_gradient_clipping(optimizer, 0.02 if algorithm == "value" else 1.0, algorithm)
        grads.append(torch.cat([p.grad.flatten() for p in module.parameters()]))
    fused_grad, lightning_grad = grads
    if algorithm == "norm":
        assert float(lightning_grad.norm()) == pytest.approx(1.0, rel=1e-4)  # the clipping did happen
    else:
        assert float(lightning_grad.abs().max()) == pytest.approx(0.02, rel=1e-6)
    torch.testing.assert_close(fused_grad, lightning_grad, rtol=1e-5, atol=1e-7)
