r"""Training the keypoint-fusion network (:mod:`handmvnet.network.keypoint_fusion`) on generated detections.

``handmvnet train --config configs/keypoint_fusion.yaml`` lands here (the ``task: keypoint_fusion`` key of
the config; :func:`is_keypoint_train_config`). No dataset: every training batch is drawn by
:class:`~handmvnet.keypoints.generator.KeypointBatchGenerator` in a data-loader worker, which also turns
the detections into the network's inputs (:func:`~handmvnet.network.keypoint_fusion.inputs_for`: rays,
the triangulation hint), so the training process only runs the network. Validation batches are drawn
once, from their own seed, for each view count in ``val_views``.

The run folder, the Lightning ``Trainer``, the checkpoints (``last.ckpt`` / ``best.ckpt`` and their
bare-network ``.pt`` twins, loadable by :func:`handmvnet.network.checkpoint.load_model`) and ``--resume``
are those of :mod:`handmvnet.training.run`. The loss is the L1 distance of the root-relative joints in
millimetres (``loss.joints_3d``), the paper's 3D term; ``val/mpjpe`` (mm) picks ``best.ckpt``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, IterableDataset

from ..config import from_dict, merge, to_dict
from ..errors import ConfigError, InputError
from ..keypoints.generator import GeneratorConfig, KeypointBatchGenerator
from .config import LoggingConfig, OptimConfig, ScheduleConfig, TrainerConfig, check_schedule

TASK = "keypoint_fusion"


@dataclass
class KeypointLossConfig:
    """``joints_3d``: weight of the L1 distance of root-relative joints, millimetres."""

    joints_3d: float = 1.0


@dataclass
class KeypointTrainConfig:
    """A keypoint-fusion training run. ``model``: a preset name (``keypoint_fusion``), a model YAML path
    or an inline mapping; ``model_overrides`` merged into it. ``batch_size`` samples per step;
    ``steps_per_epoch`` batches make an "epoch" (the stream is endless). ``val_views``: the view counts
    validated, ``val_batches`` batches of ``val_batch_size`` each. ``num_workers`` data-loader processes
    generate batches; ``threads``: torch threads per process (1 keeps small kernels fast on a busy CPU).
    """

    task: Literal["keypoint_fusion"] = TASK
    name: str = "keypoint_fusion"
    model: str | dict[str, Any] = "keypoint_fusion"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    batch_size: int = 64
    steps_per_epoch: int = 500
    val_views: list[int] = field(default_factory=lambda: [2, 4, 8])
    val_batches: int = 2
    val_batch_size: int = 128
    val_seed: int = 12345
    num_workers: int = 1
    threads: int = 1
    loss: KeypointLossConfig = field(default_factory=KeypointLossConfig)
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=2e-3, weight_decay=0.01))
    schedule: ScheduleConfig = field(default_factory=lambda: ScheduleConfig(milestones=[], interval="step"))
    trainer: TrainerConfig = field(
        default_factory=lambda: TrainerConfig(
            accelerator="cpu",
            devices=1,
            max_epochs=1000,
            accumulate_grad_batches=1,
            check_val_every_n_epoch=1,
        )
    )
    logging: LoggingConfig = field(default_factory=lambda: LoggingConfig(picture_every_n_steps=0))

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.steps_per_epoch < 1 or self.val_batch_size < 1 or self.val_batches < 0:
            raise ConfigError("batch_size, steps_per_epoch and val_batch_size must be positive")
        if self.num_workers < 0 or self.threads < 1:
            raise ConfigError("num_workers must be >= 0 and threads >= 1")
        if self.logging.picture_every_n_steps:
            raise ConfigError("logging.picture_every_n_steps must be 0 (keypoint fusion draws no crops)")


def is_keypoint_train_config(config: str | Path | None, resume: str | Path | None = None) -> bool:
    """True when the training config (or the run folder / checkpoint to resume) is a keypoint-fusion run."""
    import yaml

    from ..config import load_yaml

    if config is not None:
        try:
            return load_yaml(config).get("task") == TASK
        except InputError:
            return False
    if resume is not None:
        rp = Path(resume)
        run_dir = rp if rp.is_dir() else (rp.parent.parent if rp.parent.name == "checkpoints" else rp.parent)
        saved = run_dir / "config.yaml"
        if saved.is_file():
            data = yaml.safe_load(saved.read_text()) or {}
            return isinstance(data, dict) and data.get("task") == TASK
    return False


def model_config_of(cfg: KeypointTrainConfig) -> dict[str, Any]:
    """The resolved KeypointFusionConfig (plain dict) of a run: preset / file / mapping + overrides."""
    from ..network.keypoint_fusion import keypoint_config_from

    base = to_dict(keypoint_config_from(cfg.model))
    merged = merge(base, cfg.model_overrides) if cfg.model_overrides else base
    return to_dict(keypoint_config_from(merged))


# ------------------------------------------------------------------------------------------- data
def _inputs_batch(model_config: dict[str, Any], batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """A generated batch with the network's inputs added (``features``, ``view_mask``, ``base``,
    ``rotation``) and the raw detections dropped."""
    from ..network.keypoint_fusion import KeypointFusionConfig, inputs_for

    cfg = from_dict(KeypointFusionConfig, model_config)
    inp = inputs_for(
        cfg,
        batch["joints_2d"],
        batch["confidence"],
        batch["intrinsics"],
        batch["dist"],
        batch["cam_from_ref"],
        batch.get("joints_3d"),
    )
    out = {
        "features": inp.features,
        "view_mask": inp.view_mask,
        "base": inp.base,
        "rotation": inp.rotation,
        "joints_rel": batch["joints_rel"],
        "valid": batch["valid"],
    }
    if inp.world is not None:
        out["world"] = inp.world
    return out


class GeneratedStream(IterableDataset):
    """Endless training batches; each worker has its own generator seeded from (seed, worker, start)."""

    def __init__(
        self,
        generator: GeneratorConfig,
        model_config: dict[str, Any],
        batch_size: int,
        seed: int,
        threads: int = 1,
        start: int = 0,
    ):
        self.generator, self.model_config = generator, model_config
        self.batch_size, self.seed, self.threads, self.start = batch_size, seed, threads, start

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        info = torch.utils.data.get_worker_info()
        worker = 0 if info is None else info.id
        if info is not None:
            torch.set_num_threads(self.threads)
        gen = KeypointBatchGenerator(self.generator, seed=[self.seed, worker, self.start])
        while True:
            yield _inputs_batch(self.model_config, gen.batch(self.batch_size))


class _Fixed(Dataset):
    def __init__(self, batches: list[dict[str, Tensor]]):
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return self.batches[i]


def validation_batches(cfg: KeypointTrainConfig, model_config: dict[str, Any]) -> list[dict[str, Tensor]]:
    """``val_batches`` batches per view count of ``val_views``, from ``val_seed`` (the same every run),
    generated (no detection cache)."""
    if cfg.val_batches == 0:
        return []
    g = cfg.generator
    small = GeneratorConfig(
        **{
            **to_dict(g),
            "pose_pool": cfg.val_batch_size * cfg.val_batches,
            "rig_pool": max(8, cfg.val_batch_size // 4),
            "refresh": 0,
            "detections": [],  # generated only: comparable across runs, whatever caches train uses
        }
    )
    small.image_sizes = [list(s) for s in g.image_sizes]
    gen = KeypointBatchGenerator(small, seed=cfg.val_seed)
    return [
        _inputs_batch(model_config, gen.batch(cfg.val_batch_size, v))
        for v in cfg.val_views
        for _ in range(cfg.val_batches)
    ]


# ------------------------------------------------------------------------------------------ module
class KeypointFusionModule(pl.LightningModule):
    """Trains a :class:`~handmvnet.network.keypoint_fusion.KeypointFusionNet` (the network under
    ``model``; ``hyper_parameters`` hold ``model_config`` and ``train_config``, as for HandMvNet)."""

    def __init__(self, model_config: dict[str, Any], train_config: dict[str, Any]):
        super().__init__()
        from ..network.keypoint_fusion import KeypointFusionConfig, KeypointFusionNet

        self.save_hyperparameters({"model_config": model_config, "train_config": train_config})
        self.model = KeypointFusionNet(from_dict(KeypointFusionConfig, model_config))
        self.cfg = from_dict(KeypointTrainConfig, train_config)

    def forward(self, batch: dict[str, Tensor]):
        from ..network.keypoint_fusion import KeypointInputs

        return self.model.fuse(
            KeypointInputs(batch["features"], batch["view_mask"], batch["base"], batch["rotation"],
                           batch.get("world"))
        )

    def _step(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        out = self(batch)
        ok = batch["valid"].bool()
        gt = batch["joints_rel"]
        if not bool(ok.any()):
            return out.joints.new_zeros(()).requires_grad_()
        diff = (out.joints[ok] - gt[ok]) * 1000.0  # mm
        loss = self.cfg.loss.joints_3d * diff.abs().mean()
        mpjpe = diff.detach().norm(dim=-1).mean()
        n = int(ok.sum())
        train = stage == "train"
        self.log(
            f"{stage}/loss", loss.detach(), on_step=train, on_epoch=True, batch_size=n, prog_bar=not train
        )
        self.log(f"{stage}/mpjpe", mpjpe, on_step=train, on_epoch=True, batch_size=n, prog_bar=True)
        if stage == "val":
            self.log(
                f"val/mpjpe_v{batch['features'].shape[1]}", mpjpe, on_step=False, on_epoch=True, batch_size=n
            )
        return loss

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._step(batch, "val")

    def configure_optimizers(self):
        from .schedule import optimizer_and_schedule

        return optimizer_and_schedule(self, self.cfg.optim, self.cfg.schedule)

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        from .schedule import clip_gradients

        clip_gradients(self, optimizer, gradient_clip_val, gradient_clip_algorithm)

    def on_train_start(self) -> None:
        from .schedule import log_initial_stage

        log_initial_stage(self)


class KeypointDataModule(pl.LightningDataModule):
    """The generated training stream and the fixed validation batches of a run."""

    def __init__(self, cfg: KeypointTrainConfig, model_config: dict[str, Any], start_step: int = 0):
        super().__init__()
        self.cfg, self.model_config, self.start_step = cfg, model_config, start_step
        self.val: list[dict[str, Tensor]] = []

    def setup(self, stage: str | None = None) -> None:
        if not self.val:
            self.val = validation_batches(self.cfg, self.model_config)

    def train_dataloader(self) -> DataLoader:
        c = self.cfg
        stream = GeneratedStream(
            c.generator, self.model_config, c.batch_size, c.trainer.seed, c.threads, self.start_step
        )
        return DataLoader(
            stream, batch_size=None, num_workers=c.num_workers, persistent_workers=c.num_workers > 0
        )

    def val_dataloader(self) -> DataLoader:
        return DataLoader(_Fixed(self.val), batch_size=None)


# --------------------------------------------------------------------------------------------- runs
@dataclass
class KeypointRunSpec:
    """What :func:`fit_keypoint` needs (the fields :func:`handmvnet.training.trainer.build_trainer` reads)."""

    cfg: KeypointTrainConfig
    model_config: dict[str, Any]
    run_dir: Path
    resume_from: Path | None = None
    kind: str = TASK


def prepare_keypoint_run(
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
    resume: str | Path | None = None,
    out: str | Path | None = None,
) -> KeypointRunSpec:
    """Resolve the config and the run folder and write ``config.yaml`` (like
    :func:`handmvnet.training.run.prepare_run`)."""
    import yaml

    from ..config import apply_overrides, load_yaml
    from .trainer import RUN_DIR_ENV, new_run_dir, resume_target

    ckpt = None
    if resume is not None:
        run_dir, ckpt = resume_target(resume)
        source = Path(config) if config is not None else run_dir / "config.yaml"
        data = load_yaml(source) if config is not None else yaml.safe_load(source.read_text())
    else:
        if config is None:
            raise ConfigError("give --config FILE (or --resume RUN_DIR)")
        source = Path(config)
        data = load_yaml(source)
        run_dir = new_run_dir(Path(out) if out is not None else Path("runs"), str(data.get("name", TASK)))
    cfg = from_dict(KeypointTrainConfig, apply_overrides(data, overrides), source=source)
    check_schedule(cfg.schedule, cfg.trainer, source)
    try:
        model_config = model_config_of(cfg)
    except InputError as e:
        raise ConfigError(f"model: {e}", source) from None
    cfg.model, cfg.model_overrides = model_config, {}
    from ..keypoints.cache import load_caches

    load_caches(list(cfg.generator.detections))  # a bad cache fails here, not in a data worker
    os.environ[RUN_DIR_ENV] = str(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / ".config.yaml.tmp"
    tmp.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    os.replace(tmp, run_dir / "config.yaml")
    return KeypointRunSpec(cfg, model_config, run_dir, ckpt)


def fit_keypoint(spec: KeypointRunSpec, extra_callbacks: Sequence[Any] = (), quiet: bool = False,
                 clock: Callable[[], float] | None = None):
    """Train (or resume) a keypoint-fusion run; returns the finished Trainer. ``quiet`` and ``clock`` as
    for :func:`handmvnet.training.run.fit` (the run's ``train.log`` gets every line either way)."""
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    from .trainer import build_trainer, console_and_log, is_child_rank, save_final

    cfg = spec.cfg
    torch.set_num_threads(cfg.threads)
    pl.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    module = KeypointFusionModule(spec.model_config, to_dict(cfg))
    start = 0
    if spec.resume_from is not None:
        state = torch.load(spec.resume_from, map_location="cpu", weights_only=True)
        start = int(state.get("global_step", 0))
    dm = KeypointDataModule(cfg, spec.model_config, start)
    cfg.trainer.limit_train_batches = cfg.steps_per_epoch
    log_path = None if is_child_rank() else spec.run_dir / "train.log"
    with console_and_log(log_path, quiet, resumed=spec.resume_from):
        try:
            trainer = build_trainer(spec, has_val=cfg.val_batches > 0, extra_callbacks=extra_callbacks,
                                    quiet=quiet, clock=clock)
        except (MisconfigurationException, ValueError, ModuleNotFoundError) as e:
            raise ConfigError(f"trainer: {str(e).splitlines()[0]}") from None
        try:
            trainer.fit(module, datamodule=dm, ckpt_path=str(spec.resume_from) if spec.resume_from else None)
        except MisconfigurationException as e:
            raise ConfigError(f"trainer: {str(e).splitlines()[0]}") from None
        if trainer.global_step > 0 and not trainer.interrupted:
            save_final(trainer, spec.run_dir / "checkpoints" / "last.ckpt")
    return trainer
