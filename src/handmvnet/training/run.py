"""Run folders, the Lightning ``Trainer`` and ``--resume``.

A run folder holds everything needed to understand and continue a run::

    <run>/config.yaml            the resolved TrainConfig (the model section inlined as a full ModelConfig)
    <run>/checkpoints/last.ckpt  Lightning checkpoint (written atomically), + last.pt (bare network)
    <run>/checkpoints/best.ckpt  best validation MPJPE, + best.pt
    <run>/logs/metrics.csv       CSV log;  <run>/tb/  TensorBoard events
    <run>/train.log              everything Lightning logged or warned (the console gets it filtered)
    <run>/pictures/*.png         predictions drawn on the crops (green: ground truth, red: prediction)

Every run, however short, ends with a validation (when there is a validation split) and a checkpoint:
a run stopped by ``max_steps`` / ``max_time`` in the middle of an epoch, or one whose
``check_val_every_n_epoch`` / ``val_check_interval`` never came round, is validated once more at its
last step and ``best.ckpt`` updated if that result is the best.

``trainer.max_time`` is counted by one clock, :class:`~handmvnet.training.schedule.BudgetTimer`, which
stops the fit and drives a schedule on the fraction of the budget; its elapsed time is stored in the
checkpoint, so a resumed run continues its budget (and its schedule) where it stopped.

Resuming (``--resume``) checks the checkpoint first (a safe, complete handmvnet training checkpoint)
and writes nothing into the run folder when it is not one.

Under Lightning's DDP launcher every rank re-runs the command; the run folder chosen by rank 0 travels
to the other ranks in the environment variable ``HANDMVNET_RUN_DIR`` so they all share one folder.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import yaml

from ..config import load_yaml, merge, to_dict
from ..errors import ConfigError, InputError
from .config import (
    config_to_dict,
    load_train_config,
    resolve_loss,
    train_config_from_dict,
)
from .trainer import (
    RUN_DIR_ENV,
    RunSpec,
    build_trainer,
    console_and_log,
    is_child_rank,
    keep_if_best,
    new_run_dir,
    read_training_checkpoint,
    resume_target,
    save_final,
)


def resolve_model_config(spec: str | dict[str, Any], overrides: dict[str, Any] | None = None
                         ) -> dict[str, Any]:
    """The full ModelConfig (plain dict) of a preset name, a model YAML path or an inline mapping,
    with ``overrides`` merged in (and validated again)."""
    from ..network.config import model_config_from

    cfg = to_dict(model_config_from(spec))
    return to_dict(model_config_from(merge(cfg, overrides))) if overrides else cfg


def prepare_run(config: str | Path | None = None, overrides: Sequence[str] = (),
                resume: str | Path | None = None, out: str | Path | None = None) -> RunSpec:
    """Resolve the configuration and the run folder, and write ``config.yaml`` (rank 0 only).

    ``resume`` is a run folder (its ``checkpoints/last.ckpt`` is used) or a checkpoint file; the saved
    configuration is used, with ``overrides`` applied on top (e.g. a larger ``trainer.max_epochs``).
    """
    from ..config import apply_overrides
    from .keypoint_module import is_keypoint_train_config, prepare_keypoint_run

    if is_keypoint_train_config(config, resume):  # task: keypoint_fusion (training/keypoint_module.py)
        return prepare_keypoint_run(config, overrides, resume, out)  # type: ignore[return-value]
    if resume is not None:
        run_dir, ckpt = resume_target(resume)
        # check the checkpoint before anything is written into the run folder
        saved_config = read_training_checkpoint(ckpt)["hyper_parameters"]["train_config"]
        saved = run_dir / "config.yaml"
        if config is not None:
            data, source = load_yaml(config), Path(config)
        elif saved.is_file():
            data, source = load_yaml(saved), saved
        else:
            data, source = saved_config, ckpt
        cfg = train_config_from_dict(apply_overrides(data, overrides), source=source)
    else:
        if config is None:
            raise ConfigError("give --config FILE (or --resume RUN_DIR)")
        cfg = load_train_config(config, overrides)
        ckpt = None
        env_dir = os.environ.get(RUN_DIR_ENV)
        if env_dir and is_child_rank():
            run_dir = Path(env_dir)
        else:
            run_dir = new_run_dir(Path(out) if out is not None else Path("runs"), cfg.name)
    try:
        model_config = resolve_model_config(cfg.model, cfg.model_overrides)
    except InputError as e:
        raise ConfigError(f"model: {e}") from None
    cfg.model, cfg.model_overrides = model_config, {}
    resolve_loss(cfg.loss, bool(model_config.get("use_camera", True)))
    os.environ[RUN_DIR_ENV] = str(run_dir)
    if not is_child_rank():
        run_dir.mkdir(parents=True, exist_ok=True)
        tmp = run_dir / ".config.yaml.tmp"
        tmp.write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
        os.replace(tmp, run_dir / "config.yaml")
    return RunSpec(cfg, model_config, run_dir, ckpt)


def fit(spec: RunSpec, extra_callbacks: Sequence[Any] = (), datasets: dict[str, Any] | None = None,
        quiet: bool = False, clock: Callable[[], float] | None = None):
    """Train (or resume) the run; returns the finished Trainer. ``quiet``: no progress bar and only
    warnings and errors on the console (``train.log`` gets everything either way); ``clock``: the
    seconds counter of the ``max_time`` budget (default ``time.monotonic``; tests mock it)."""
    if getattr(spec, "kind", None) == "keypoint_fusion":  # training/keypoint_module.py
        from .keypoint_module import fit_keypoint

        return fit_keypoint(spec, extra_callbacks, quiet=quiet, clock=clock)  # type: ignore[arg-type]

    from .datamodule import HandDataModule
    from .module import HandMvNetModule

    cfg = spec.cfg
    pl.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    module = HandMvNetModule(spec.model_config, cfg)
    dm = HandDataModule(cfg.data, module.model.input_spec, seed=cfg.trainer.seed, datasets=datasets)
    dm.setup("fit")
    has_val = "val" in dm.datasets and len(dm.datasets["val"]) > 0
    if len(dm.datasets["train"]) == 0:
        raise ConfigError(f"split '{cfg.data.train_split}' of {cfg.data.root} has no samples")
    t = cfg.trainer
    batches = -(-len(dm.datasets["train"]) // cfg.data.batch_size)
    if (has_val and isinstance(t.val_check_interval, int) and t.check_val_every_n_epoch is not None
            and t.val_check_interval > batches):
        raise ConfigError(f"'trainer.val_check_interval' ({t.val_check_interval} steps) exceeds the "
                          f"{batches} batches of an epoch; set 'trainer.check_val_every_n_epoch: null' to "
                          "count steps across epochs")
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    log_path = None if is_child_rank() else spec.run_dir / "train.log"
    with console_and_log(log_path, quiet, resumed=spec.resume_from):
        tracker = _ValidationTracker()
        try:
            trainer = build_trainer(spec, has_val, [*extra_callbacks, tracker], quiet=quiet, clock=clock)
        except (MisconfigurationException, ValueError, ModuleNotFoundError) as e:  # Trainer's own checks
            raise ConfigError(f"trainer: {str(e).splitlines()[0]}") from None
        try:
            trainer.fit(module, datamodule=dm, weights_only=True,
                        ckpt_path=str(spec.resume_from) if spec.resume_from else None)
        except MisconfigurationException as e:
            raise ConfigError(f"trainer: {str(e).splitlines()[0]}") from None
        if trainer.global_step > 0 and not trainer.interrupted:
            ckpt_dir = spec.run_dir / "checkpoints"
            if has_val and tracker.step != trainer.global_step:
                trainer.validate(module, datamodule=dm, verbose=False)
                keep_if_best(trainer, ckpt_dir / "best.ckpt")
            save_final(trainer, ckpt_dir / "last.ckpt")
    return trainer


class _ValidationTracker(pl.Callback):
    """Remembers the optimiser step of the latest validation of the fit (not the sanity check)."""

    step = -1

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.sanity_checking:
            self.step = trainer.global_step
