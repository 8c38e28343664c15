"""The Lightning module: one HandMvNet network, the losses of PAPER.md §3, AdamW + MultiStepLR (or a
schedule on the fraction of the run's budget, :mod:`handmvnet.training.schedule`).

The network lives under the attribute ``model`` (so its checkpoint keys carry the ``model.`` prefix),
and ``hyper_parameters`` hold ``model_config`` (a plain dict of the network's ModelConfig) and
``train_config`` (the resolved :class:`~handmvnet.training.config.TrainConfig` as plain data), so
``handmvnet.load_model`` can rebuild the network from a Lightning checkpoint and a run can be resumed
from the checkpoint alone. Everything written into a checkpoint is plain data or tensors, so the file
loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import random
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.utilities.rank_zero import rank_zero_info
from torch import Tensor

from .config import TrainConfig, config_to_dict, resolve_loss
from .losses import compute_losses, mpjpe_mm
from .schedule import budget_fraction, clip_gradients, log_initial_stage, optimizer_and_schedule


def _rng_state() -> dict[str, Any]:
    """Global RNG states as tensors and plain lists (weights_only-safe)."""
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global state is what libraries use
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": [list(random.getstate()[1]), random.getstate()[0]],
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, n["pos"], n["has_gauss"], n["gauss"]))  # noqa: NPY002
    internal, version = state["python"]
    random.setstate((version, tuple(internal), None))


class HandMvNetModule(pl.LightningModule):
    """Trains a HandMvNet network.

    Args:
        model_config: plain dict of the network's ModelConfig (``handmvnet.build_model`` input).
        cfg: the resolved :class:`~handmvnet.training.config.TrainConfig`; its ``loss``, ``optim`` and
            ``schedule`` sections are used as they are (``loss.reprojection`` is settled here when None).
    """

    def __init__(self, model_config: dict[str, Any], cfg: TrainConfig):
        super().__init__()
        from ..network.model import build_model

        self.uses_camera = bool(model_config.get("use_camera", True))
        self.loss_cfg = resolve_loss(cfg.loss, self.uses_camera)
        self.optim_cfg, self.schedule_cfg = cfg.optim, cfg.schedule
        self.view_dropout_cfg = cfg.data.view_dropout
        self._full_rig_logged = False
        self.save_hyperparameters({"model_config": model_config, "train_config": config_to_dict(cfg)})
        self.model = build_model(model_config)
        if cfg.trainer.channels_last:  # the network feeds its backbone NHWC crops when its weights are
            self.model.to(memory_format=torch.channels_last)
        #: the latest (batch, output) of sample 0, detached on the CPU, for the picture callback
        self.last_visual: dict[str, dict[str, Tensor]] = {}
        self._running: dict[str, float] = {}
        self._running_n = 0

    # -- forward ------------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], view_mask: Tensor | None = None):
        """Run the network on a collated batch (images (B, V, 3, S, S), boxes (B, V, 4), intrinsics).

        ``view_mask``: the views the fusion sees (default the batch's ``view_mask``). No extrinsics are
        passed: the absolute root is not trained, and the losses project with the batch's own
        ``cam_from_ref``.
        """
        return self.model(
            batch["images"], batch["boxes"],
            intrinsics=batch["intrinsics"] if self.uses_camera else None,
            view_mask=batch.get("view_mask") if view_mask is None else view_mask,
        )

    def _fusion_mask(self, batch: dict[str, Tensor], stage: str) -> Tensor | None:
        """The view dropout's ``fusion_mask`` of a training batch while dropout is on (before
        ``view_dropout.until_frac`` of the budget), else None (the batch's ``view_mask``)."""
        if stage != "train" or "fusion_mask" not in batch:
            return None
        until = self.view_dropout_cfg.until_frac
        if until is not None and budget_fraction(self._trainer) >= until:
            if not self._full_rig_logged:
                self._full_rig_logged = True
                step = self._trainer.global_step if self._trainer is not None else 0
                rank_zero_info(f"view dropout: off from step {step} ({100 * until:.0f}% of the budget "
                               "spent), the full rig to the end")
            return None
        return batch["fusion_mask"]

    def _step(self, batch: dict[str, Tensor], stage: str) -> dict[str, Tensor]:
        out = self(batch, self._fusion_mask(batch, stage))
        terms = compute_losses(out, batch, self.loss_cfg)
        terms["mpjpe"] = mpjpe_mm(out.joints.detach(), batch["joints_rel"])
        bs = int(batch["images"].shape[0])
        on_step = stage == "train"
        for k, v in terms.items():
            if k in ("loss", "mpjpe"):
                continue
            self.log(f"{stage}/{k}", v.detach(), on_step=on_step, on_epoch=True, batch_size=bs,
                     sync_dist=not on_step)
        self.log(f"{stage}/loss", terms["loss"].detach(), prog_bar=not on_step, on_step=on_step,
                 on_epoch=True, batch_size=bs, sync_dist=not on_step)
        self.log(f"{stage}/mpjpe", terms["mpjpe"], prog_bar=not on_step, on_step=on_step, on_epoch=True,
                 batch_size=bs, sync_dist=not on_step)
        if on_step:  # the progress bar shows running means of loss and MPJPE (the last ~50 steps)
            self.log("train/lr", float(self.trainer.optimizers[0].param_groups[0]["lr"]), on_step=True,
                     on_epoch=False, batch_size=bs)
            self._running_n += 1
            a = max(0.02, 1.0 / self._running_n)
            for k in ("loss", "mpjpe"):
                v = float(terms[k].detach())
                self._running[k] = (1 - a) * self._running.get(k, v) + a * v
                self.log(k, self._running[k], prog_bar=True, logger=False, on_step=True, on_epoch=False)
        self._keep_visual(stage, batch, out)
        return terms

    def _keep_visual(self, stage: str, batch: dict[str, Tensor], out) -> None:
        self.last_visual[stage] = {
            "images": batch["images"][0].detach().float().cpu(),
            "gt_2d": batch["joints_2d_crop"][0].detach().float().cpu(),
            "pred_2d": out.joints_2d[0].detach().float().cpu(),
            "view_mask": batch["view_mask"][0].detach().float().cpu(),
        }

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "train")["loss"]

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._step(batch, "val")

    # -- optimisation -------------------------------------------------------------------------------------
    def configure_optimizers(self):
        return optimizer_and_schedule(self, self.optim_cfg, self.schedule_cfg)

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        clip_gradients(self, optimizer, gradient_clip_val, gradient_clip_algorithm)

    def on_train_start(self) -> None:
        log_initial_stage(self)

    # -- exact resume -------------------------------------------------------------------------------------
    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        if dm is not None and hasattr(dm, "note_train_batch"):
            dm.note_train_batch()

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["rng_state"] = _rng_state()
        # the usual (NCHW) layout whatever memory format the run trains in
        checkpoint["state_dict"] = {k: v.contiguous() for k, v in checkpoint["state_dict"].items()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if "rng_state" in checkpoint:
            _set_rng_state(checkpoint["rng_state"])
