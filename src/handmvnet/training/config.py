"""Typed training configuration (:class:`TrainConfig`), read from YAML with ``--set key=value`` overrides.

Only :func:`load_train_config` / :func:`train_config_from_dict` turn raw data into a :class:`TrainConfig`;
an unknown key, a wrong type or a missing dataset path raises :class:`~handmvnet.errors.ConfigError`
(one line naming the file), which the CLI prints before exiting with status 2.

Units of the loss terms (the defaults are the weights of PAPER.md §3):

* ``heatmap``: MSE between predicted heatmap logits and the Gaussian targets (peak ≈ 0.2), weight 10;
* ``joints_2d``: L1 in crop pixels, weight 1;
* ``joints_3d``: L1 on root-relative joints **in millimetres**, weight 1 — the reference code's
  ``1000 × L1(metres)``, written in the unit it really is;
* ``g2d`` / ``p2d``: L1 in crop pixels between the predicted 3D joints (with the ground-truth root)
  projected into every view and the ground-truth / predicted 2D joints, weights 1 / 0.5.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..config import apply_overrides, from_dict, load_yaml, to_dict
from ..data.registry import FORMATS, DatasetOptions, adapter_options
from ..data.transforms import Augmentation
from ..errors import ConfigError, InputError


@dataclass
class TransformConfig:
    """Training-target settings of :class:`~handmvnet.data.transforms.MultiViewTransform`: heatmap σ in
    crop pixels, heatmap peak and mode, where crop boxes come from (``joints``: the model's box rule;
    ``given``: the dataset's boxes), padding to a fixed view count. The crop contract itself (crop and
    heatmap sizes, box scale, normalisation) is the model's input spec (``model_overrides.input``,
    :class:`handmvnet.codec.InputConfig`), saved in every checkpoint so eval and infer crop alike."""

    sigma_px: float = 2.0
    heatmap_peak: float = 1.0
    heatmap_mode: Literal["area", "sample"] = "area"
    box_source: Literal["joints", "given"] = "joints"
    pad_views: int | None = None


@dataclass
class ViewDropout:
    """Random view subsets in training, so that one model serves every subset of its rig.

    With probability ``prob`` a training sample keeps only ``k`` of its V views, ``k`` drawn uniformly
    from ``min_views .. V-1``; the reference view is always kept and the other kept views are drawn
    uniformly. Dropped views are *masked* (``view_mask`` False), not removed: the network and every loss
    ignore them, while images, cameras, boxes and labels keep their indices. ``random_reference`` also
    draws the reference view uniformly from the V views (before the dropout); the sample's views are then
    reordered with it first and its 3D labels re-based onto its camera (see
    :func:`handmvnet.training.views.draw_views`). The draws come from ``(trainer.seed, epoch, index)``
    like the augmentation, so resumed runs stay exact.

    ``supervise_dropped`` (default on): a dropped view is hidden from the *fusion* only. Its crop goes
    through the backbone in any case, and its 2D labels exist, so its heatmap and 2D losses (and the
    reprojection of the fused 3D into it) still train the network; off, a dropped view takes no part in
    any loss either, as a view that is really missing. ``until_frac``: view dropout stops once this
    fraction of the run's budget is spent (:func:`handmvnet.training.schedule.budget_fraction`), so the
    last learning-rate stage fine-tunes on the full rig; None keeps it to the end.
    """

    enabled: bool = False
    min_views: int = 2
    prob: float = 0.5
    random_reference: bool = False
    supervise_dropped: bool = True
    until_frac: float | None = None


@dataclass
class ContextSwap:
    """Training views shown in front of another scene, so that a model cannot lean on its renders' scene.

    With probability ``prob`` per training view, the pixels of the crop outside the view's hand mask
    (the native format's ``mask_<v>.png``: the hand's visible pixels) are replaced by a patch of one of
    ``bank`` backgrounds (``backgrounds``, below), so the arm, the shadows and the table go with the
    scene; the objects (held, standing, floating) stay where the dataset has their masks
    (``objects_<v>.png``, written by ``handmvnet synth``). Drawn from ``(trainer.seed, epoch, index)`` on
    top of the (cached) crops, like view dropout; see :mod:`handmvnet.training.context`. Needs a dataset with
    hand masks (``format: native`` rendered with masks, ``handmvnet synth``'s default).

    ``backgrounds``: which of the generator's backgrounds fill the bank: ``realistic`` (rooms and
    photographs), ``random`` (the classic style's procedural patterns: gradients, noise, stripes,
    checkerboards and blurry shapes in random colours, the domain-randomisation kind) or ``both`` (every
    other one). ``folder``: a folder of your own images (JPEG/PNG, searched recursively), for instance
    frames of your rig's cameras with nobody in them; 70 % of the bank's backgrounds are then random crops
    of them, as ``handmvnet synth --backgrounds`` does.

    ``occluders``: the probability per training view (swapped or not) of one or two shapes in front of
    the hand (ellipses, boxes and polygons, 15–45 % of the crop, over a random joint, filled with a patch
    of the bank): things between a camera and the hand (another hand, a tool, a part of the rig). The
    labels stay, so the network learns to place the joints it cannot see. Needs no masks.
    """

    prob: float = 0.0
    bank: int = 64
    backgrounds: Literal["realistic", "random", "both"] = "realistic"
    folder: Path | None = None
    occluders: float = 0.0


@dataclass
class DataConfig:
    """Which dataset to read and how to batch it.

    ``format`` is a :mod:`handmvnet.data.registry` format (``native``, ``dexycb``, ...); ``root`` its
    folder (a relative path is taken relative to the working directory). ``views`` selects a subset of
    the cameras (indices into the dataset's view order; the first one becomes the reference).
    ``options`` go to the dataset adapter (e.g. ``mano_dir`` for dexycb; an option the format does not
    take is an error), ``transform`` to ``MultiViewTransform``, ``augmentation`` is the training
    augmentation when ``augment`` is on (keys given override ``Augmentation.default_train()``,
    photometric, as the reference code); ``view_dropout`` draws random view subsets of the training
    samples (:class:`ViewDropout`). ``cache`` keeps the transformed training samples in memory after
    their first epoch (about 0.3 MB per 4-view sample of 64 px crops; held by each loader worker):
    without augmentation a sample's crops and heatmaps are the same in every epoch, so later epochs
    skip decoding and cropping; needs ``augment: false`` and no ``view_dropout.random_reference``
    (view dropout's masks are still drawn for every epoch). ``context_swap`` puts training views in
    front of other scenes (:class:`ContextSwap`; off by default).
    """

    format: str = "native"
    root: Path | None = None
    train_split: str = "train"
    val_split: str | None = "val"
    views: list[int] | None = None
    batch_size: int = 2
    val_batch_size: int | None = None
    num_workers: int = 0
    augment: bool = True
    limit_train_samples: int | None = None
    limit_val_samples: int | None = None
    options: DatasetOptions = field(default_factory=DatasetOptions)
    transform: TransformConfig = field(default_factory=TransformConfig)
    augmentation: Augmentation = field(default_factory=Augmentation.default_train)
    view_dropout: ViewDropout = field(default_factory=ViewDropout)
    cache: bool = False
    context_swap: ContextSwap = field(default_factory=ContextSwap)


@dataclass
class LossConfig:
    """Loss weights (PAPER.md §3) and switches; see the module docstring for the units."""

    heatmap: float = 10.0
    joints_2d: float = 1.0
    joints_3d: float = 1.0
    g2d: float = 1.0
    p2d: float = 0.5
    #: reprojection losses: None = on exactly when the model uses cameras (the paper's "with camera");
    #: :func:`resolve_loss` settles it when the run's model is known
    reprojection: bool | None = None
    #: P2D compares the projected 3D joints with the *detached* predicted 2D joints, so it pulls the 3D
    #: branch towards the 2D one, not the 2D joints towards a poor early 3D estimate
    p2d_detach: bool = True
    #: drop 2D terms of joints outside the crop (and outside the image when its size is known)
    mask_outside: bool = True
    #: drop 2D / G2D terms of joints whose ``joints_vis`` is 0
    use_visibility: bool = True
    #: compare ``joints - joints[wrist]`` (as MPJPE_rel does) instead of the raw output in the 3D and
    #: reprojection terms; off in the paper's recipe, where the wrist output is trained towards 0
    recenter: bool = False


@dataclass
class OptimConfig:
    """AdamW (PAPER.md §3: lr 1e-4, weight decay 0.05)."""

    lr: float = 1e-4
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.999)
    #: AdamW's fused kernel (the same update, one pass over all parameters: the quick start's steps ~7 %
    #: faster on a 2-core CPU, benchmarks/bench_train_step.py); not used with ``16-mixed`` precision,
    #: whose gradient scaler Lightning unscales itself before clipping
    fused: bool = True


@dataclass
class ScheduleConfig:
    """The learning-rate schedule (see :mod:`handmvnet.training.schedule`).

    By default MultiStepLR over epochs (DexYCB / MVHand: 20/40/60/80, γ 0.75; HO3D: 15/30/45/60, γ 0.5)
    or optimiser steps (``interval: step``). With ``milestones_frac``, ``warmup_frac`` > 0 or
    ``kind: cosine`` the schedule runs on the fraction of the run's budget spent instead — the elapsed
    training time over ``trainer.max_time`` (or ``global_step / trainer.max_steps``, whichever is
    further), so the same config reaches its stages at the same point of the budget on any machine;
    ``milestones`` and ``interval`` are then unused.
    """

    milestones: list[int] = field(default_factory=lambda: [20, 40, 60, 80])
    gamma: float = 0.75
    #: "epoch": milestones count epochs; "step": they count optimiser steps (for short runs)
    interval: Literal["epoch", "step"] = "epoch"
    #: milestones as fractions of the budget, increasing, in (0, 1): the lr is multiplied by ``gamma`` at
    #: each (``kind: step``)
    milestones_frac: list[float] | None = None
    #: linear warm-up from 1 % to 100 % of the lr over this fraction of the budget
    warmup_frac: float = 0.0
    #: "step": ``gamma`` at each of ``milestones_frac``; "cosine": half a cosine from the lr to 0 between
    #: the end of the warm-up and the end of the budget
    kind: Literal["step", "cosine"] = "step"

    @property
    def by_fraction(self) -> bool:
        """Whether the schedule runs on the fraction of the budget (else on step / epoch counts)."""
        return self.milestones_frac is not None or self.warmup_frac > 0 or self.kind == "cosine"


@dataclass
class TrainerConfig:
    """Lightning ``Trainer`` settings (DDP with ``strategy: ddp``, ``devices``, ``num_nodes``)."""

    accelerator: str = "auto"
    devices: int | str | list[int] = "auto"
    num_nodes: int = 1
    strategy: str = "auto"
    precision: str = "32-true"   # "bf16-mixed" for mixed precision
    max_epochs: int = 100
    max_steps: int = -1
    max_time: str | None = None  # "DD:HH:MM:SS"
    gradient_clip_val: float | None = 1.0
    accumulate_grad_batches: int = 2
    deterministic: bool = False
    seed: int = 0
    val_check_interval: int | float | None = None  # int: steps, float: fraction of an epoch
    check_val_every_n_epoch: int | None = 1
    limit_train_batches: int | float | None = None
    limit_val_batches: int | float | None = None
    num_sanity_val_steps: int = 0
    log_every_n_steps: int = 10
    #: also write ``last.ckpt`` every this many optimiser steps (0 = only at validation / epoch end)
    checkpoint_every_n_steps: int = 0
    #: train the convolutions in channels_last (NHWC) memory: the quick start's steps ~15 % faster on a
    #: 2-core AVX2 CPU (benchmarks/bench_train_step.py); checkpoints keep the usual layout either way
    channels_last: bool = True


@dataclass
class LoggingConfig:
    """Loggers, progress bar and prediction pictures."""

    csv: bool = True
    tensorboard: bool = True
    progress_bar: bool = True
    #: write a picture of predictions every this many optimiser steps (0 = never); also once per validation
    picture_every_n_steps: int = 500
    picture_views: int = 4


@dataclass
class TrainConfig:
    """A whole training run. ``model``: a preset name, a model YAML path or an inline ModelConfig mapping."""

    model: str | dict[str, Any] = "cpu_small"
    #: merged into the resolved model config, e.g. ``{backbone: {pretrained: true}}`` or via
    #: ``--set model_overrides.fusion.layers=7``
    model_overrides: dict[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    name: str = "run"
    #: evaluation protocol for validation / eval of a native dataset: dexycb (0–20 mm AUC), ho3d, mvhand
    protocol: str = "dexycb"


def train_config_from_dict(data: dict[str, Any], source: str | Path | None = None,
                           check_paths: bool = True) -> TrainConfig:
    """Validate raw data into a :class:`TrainConfig`; ``source`` names the file in error messages."""
    cfg = from_dict(TrainConfig, data, source=source)
    if cfg.data.root is not None:
        cfg.data.root = cfg.data.root.expanduser().resolve()
    if cfg.data.batch_size < 1:
        raise ConfigError(f"'data.batch_size' must be at least 1, got {cfg.data.batch_size}", source)
    if cfg.trainer.seed < 0:
        raise ConfigError(f"'trainer.seed' must be non-negative, got {cfg.trainer.seed}", source)
    if cfg.trainer.accumulate_grad_batches < 1:
        raise ConfigError("'trainer.accumulate_grad_batches' must be at least 1", source)
    if cfg.data.views is not None and len(cfg.data.views) < 1:
        raise ConfigError("'data.views' must name at least one view", source)
    if cfg.data.format not in FORMATS:
        raise ConfigError(f"'data.format' must be one of {', '.join(FORMATS)}, got {cfg.data.format!r}",
                          source)
    adapter_options(cfg.data.format, cfg.data.options, source)  # an option this format does not take
    _check_view_dropout(cfg.data.view_dropout, cfg.trainer, source)
    vd = cfg.data.view_dropout
    if cfg.data.cache and (cfg.data.augment or vd.enabled and vd.random_reference):
        raise ConfigError("'data.cache' keeps each transformed training sample for every epoch, so the "
                          "transform must draw nothing: set 'data.augment: false' and no "
                          "'data.view_dropout.random_reference'", source)
    cs = cfg.data.context_swap
    if not 0.0 <= cs.prob <= 1.0:
        raise ConfigError(f"'data.context_swap.prob' must be in [0, 1], got {cs.prob}", source)
    if not 0.0 <= cs.occluders <= 1.0:
        raise ConfigError(f"'data.context_swap.occluders' must be in [0, 1], got {cs.occluders}", source)
    if cs.bank < 1:
        raise ConfigError(f"'data.context_swap.bank' must be at least 1, got {cs.bank}", source)
    if cs.folder is not None:
        cs.folder = cs.folder.expanduser().resolve()
        if check_paths:
            from ..synth.scene import list_background_images

            try:
                list_background_images(cs.folder)
            except InputError as e:
                raise ConfigError(f"'data.context_swap.folder': {e}", source) from None
    if cs.prob > 0 and cfg.data.format != "native":
        raise ConfigError("'data.context_swap' needs the hand masks of the native format (handmvnet synth "
                          f"stores them), not format {cfg.data.format!r}", source)
    check_schedule(cfg.schedule, cfg.trainer, source)
    if check_paths:
        if cfg.data.root is None:
            raise ConfigError("missing key 'data.root' (the dataset folder)", source)
        if not cfg.data.root.exists():
            raise ConfigError(f"dataset path 'data.root' does not exist: {cfg.data.root}", source)
        if cs.prob > 0 and cfg.data.format == "native":
            _check_hand_masks(cfg.data.root, source)
    return cfg


def _check_hand_masks(root: Path, source: str | Path | None) -> None:
    """The context swap cuts each view along its hand mask: refuse a native dataset rendered without them
    (``handmvnet synth --no-masks``) when the config is read, not at the first training batch."""
    from ..data.native import sample_without_masks

    folder = sample_without_masks(root)
    if folder is not None:
        raise ConfigError(f"'data.context_swap' needs the hand masks (mask_<v>.png, which handmvnet synth "
                          f"writes unless --no-masks), and {folder} has none", source)


def _check_view_dropout(vd: ViewDropout, t: TrainerConfig, source: str | Path | None) -> None:
    if vd.min_views < 2:
        raise ConfigError(f"'data.view_dropout.min_views' must be at least 2 (the network fuses 2 or more "
                          f"views), got {vd.min_views}", source)
    if not 0.0 <= vd.prob <= 1.0:
        raise ConfigError(f"'data.view_dropout.prob' must be in [0, 1], got {vd.prob}", source)
    if vd.until_frac is not None and not 0.0 < vd.until_frac <= 1.0:
        raise ConfigError(f"'data.view_dropout.until_frac' must be in (0, 1] or null, got {vd.until_frac}",
                          source)
    has_budget = bool(budget_seconds(t.max_time, source)) or t.max_steps > 0
    if vd.enabled and vd.until_frac is not None and not has_budget:
        raise ConfigError("'data.view_dropout.until_frac' is a fraction of the run's budget: set "
                          "'trainer.max_time' or 'trainer.max_steps'", source)


def budget_seconds(max_time: str | None, source: str | Path | None = None) -> float | None:
    """``trainer.max_time`` ("DD:HH:MM:SS", Lightning's format) in seconds; None stays None."""
    if max_time is None:
        return None
    m = re.fullmatch(r"(\d+):(\d\d):(\d\d):(\d\d)", str(max_time).strip())
    if m is None:
        raise ConfigError(f"'trainer.max_time' must be DD:HH:MM:SS, got {max_time!r}", source)
    d, h, mi, s = (int(x) for x in m.groups())
    return float(((d * 24 + h) * 60 + mi) * 60 + s)


def check_schedule(s: ScheduleConfig, t: TrainerConfig, source: str | Path | None) -> None:
    budget = budget_seconds(t.max_time, source)
    if not s.by_fraction:
        return
    if (budget is None or budget <= 0) and t.max_steps <= 0:
        raise ConfigError("'schedule.milestones_frac', 'warmup_frac' and 'kind: cosine' count fractions of "
                          "the run's budget: set 'trainer.max_time' or 'trainer.max_steps'", source)
    fr = list(s.milestones_frac or [])
    if s.kind == "cosine" and fr:
        raise ConfigError("'schedule.milestones_frac' has no use with 'kind: cosine'", source)
    if any(not 0.0 < f < 1.0 for f in fr) or any(b <= a for a, b in zip(fr, fr[1:])):
        raise ConfigError(f"'schedule.milestones_frac' must increase strictly inside (0, 1), got {fr}",
                          source)
    if not 0.0 <= s.warmup_frac < (fr[0] if fr else 1.0):
        raise ConfigError(f"'schedule.warmup_frac' must be in [0, {fr[0] if fr else 1}) (it ends before the "
                          f"first milestone), got {s.warmup_frac}", source)


def load_train_config(path: str | Path, overrides: list[str] | tuple[str, ...] = (),
                      check_paths: bool = True) -> TrainConfig:
    """Read ``path`` (YAML), apply ``key=value`` overrides and validate it."""
    data = apply_overrides(load_yaml(path), overrides)
    return train_config_from_dict(data, source=path, check_paths=check_paths)


def resolve_loss(loss: LossConfig, uses_camera: bool) -> LossConfig:
    """``loss`` with ``reprojection`` settled for a model that does (not) use cameras (in place)."""
    if loss.reprojection is None:
        loss.reprojection = uses_camera
    return loss


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain YAML/torch-safe data of ``cfg`` (paths as strings, tuples as lists)."""
    return to_dict(cfg)
