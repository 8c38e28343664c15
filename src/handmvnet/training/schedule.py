r"""Learning-rate schedules on the fraction of a run's budget, and the clock that measures it.

A time-budgeted run (``trainer.max_time``) stops after a wall-clock budget whatever the machine's speed,
so milestones counted in steps are reached by a fast machine early and by a slow one never. Here the
schedule reads the **fraction of the budget spent**,

.. math:: f = \max\left(\frac{t}{T_{max}}, \frac{s}{S_{max}}\right) \in [0, 1]

with ``t`` the training time elapsed (validations included, as Lightning's ``Timer`` counts it), ``T``
``trainer.max_time``, ``s`` the optimiser step and ``S`` ``trainer.max_steps`` (either term only when
its budget is set), and the learning rate is :math:`lr_0 \cdot g(f)`:

* warm-up, :math:`f < w`: :math:`g = 0.01 + 0.99 f / w` (``warmup_frac`` w);
* ``kind: step``: :math:`g = \gamma^{\#\{m_i \le f\}}` (``milestones_frac`` m, ``gamma``);
* ``kind: cosine``: :math:`g = \frac12 (1 + \cos(\pi (f - w) / (1 - w)))`.

The clock is :class:`BudgetTimer`, Lightning's ``Timer`` (it stops the fit at ``max_time`` and stores
the elapsed time in the checkpoint, so a resumed run continues its clock) on an injectable clock
function: one clock both stops the run and drives the schedule, and tests can mock it. Under DDP the
fraction of rank 0 is broadcast, so every rank changes stage at the same step.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import torch
from lightning.pytorch.callbacks import Timer
from lightning.pytorch.trainer.states import RunningStage
from lightning.pytorch.utilities.rank_zero import rank_zero_info

from .config import OptimConfig, ScheduleConfig

#: the warm-up starts at this fraction of the learning rate
WARMUP_START = 0.01


def lr_factor(fraction: float, cfg: ScheduleConfig) -> float:
    """The multiplier :math:`g(f)` of the base learning rate at budget fraction ``fraction``."""
    f = min(max(float(fraction), 0.0), 1.0)
    w = cfg.warmup_frac
    if f < w:
        return WARMUP_START + (1.0 - WARMUP_START) * f / w
    if cfg.kind == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * (f - w) / (1.0 - w)))
    return cfg.gamma ** sum(1 for m in cfg.milestones_frac or [] if m <= f)


def stage_of(fraction: float, cfg: ScheduleConfig) -> str:
    """The name of the schedule's stage at ``fraction``: ``warm-up``, ``cosine`` or ``stage k/n``."""
    f = min(max(float(fraction), 0.0), 1.0)
    if f < cfg.warmup_frac:
        return "warm-up"
    if cfg.kind == "cosine":
        return "cosine"
    ms = cfg.milestones_frac or []
    return f"stage {1 + sum(1 for m in ms if m <= f)}/{len(ms) + 1}"


class FractionSchedule(torch.optim.lr_scheduler.LRScheduler):
    """``lr = base_lr · lr_factor(fraction())``, stepped after every optimiser step.

    Args:
        optimizer: the optimiser.
        cfg: the schedule (``warmup_frac``, ``kind``, ``milestones_frac``, ``gamma``).
        fraction: returns the fraction of the budget spent, in [0, 1].
        on_stage: called as ``on_stage(stage, fraction, lrs)`` when :func:`stage_of` changes (not for the
            initial stage, set while constructing).

    Its state is plain data (the callables and the config stay out of the checkpoint).
    """

    _unsaved = ("cfg", "fraction", "on_stage")

    def __init__(self, optimizer: torch.optim.Optimizer, cfg: ScheduleConfig, fraction: Callable[[], float],
                 on_stage: Callable[[str, float, list[float]], None] | None = None):
        self.cfg, self.fraction, self.on_stage = cfg, fraction, None
        self.stage: str | None = None
        super().__init__(optimizer)  # its first step sets the initial stage silently: a resumed run
        self.on_stage = on_stage     # restores its own stage from the checkpoint after this

    def get_lr(self) -> list[float]:
        f = min(max(float(self.fraction()), 0.0), 1.0)
        lrs = [base * lr_factor(f, self.cfg) for base in self.base_lrs]
        stage = stage_of(f, self.cfg)
        if stage != self.stage:
            self.stage = stage
            if self.on_stage is not None:
                self.on_stage(stage, f, lrs)
        return lrs

    def state_dict(self) -> dict[str, Any]:
        return {k: v for k, v in super().state_dict().items() if k not in self._unsaved}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict({k: v for k, v in state_dict.items() if k not in self._unsaved})


class BudgetTimer(Timer):
    """Lightning's ``Timer`` (stops the fit after ``duration_s`` of training; the elapsed time travels in
    the checkpoint) reading ``clock`` (seconds, monotonic; default ``time.monotonic``) instead of the
    system clock, so tests can drive it."""

    def __init__(self, duration_s: float, clock: Callable[[], float] | None = None):
        super().__init__(duration=timedelta(seconds=float(duration_s)), interval="step")
        self.clock = clock or time.monotonic

    @property
    def state_key(self) -> str:
        return "Timer"  # the key of Lightning's own Timer: runs checkpointed with it resume their clock

    @property
    def duration_s(self) -> float:
        return float(self._duration or 0.0)

    def time_elapsed(self, stage: str = RunningStage.TRAINING) -> float:
        stage = RunningStage(stage)
        start, end = self._start_time[stage], self._end_time[stage]
        offset = self._offset if stage == RunningStage.TRAINING else 0.0
        if start is None:
            return float(offset)
        return (self.clock() if end is None else end) - start + offset

    def _mark(self, table: dict, stage: RunningStage) -> None:
        table[stage] = self.clock()

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        self._mark(self._start_time, RunningStage.TRAINING)
        self._end_time[RunningStage.TRAINING] = None  # a second fit of the same Trainer runs on

    def on_train_end(self, trainer: Any, pl_module: Any) -> None:
        self._mark(self._end_time, RunningStage.TRAINING)

    def on_validation_start(self, trainer: Any, pl_module: Any) -> None:
        self._mark(self._start_time, RunningStage.VALIDATING)

    def on_validation_end(self, trainer: Any, pl_module: Any) -> None:
        self._mark(self._end_time, RunningStage.VALIDATING)

    def on_test_start(self, trainer: Any, pl_module: Any) -> None:
        self._mark(self._start_time, RunningStage.TESTING)

    def on_test_end(self, trainer: Any, pl_module: Any) -> None:
        self._mark(self._end_time, RunningStage.TESTING)


def budget_fraction(trainer: Any) -> float:
    """The fraction of ``trainer``'s budget spent (see the module docstring); 0 without a budget."""
    if trainer is None:
        return 0.0
    parts = []
    timer = next((c for c in trainer.callbacks if isinstance(c, BudgetTimer)), None)
    if timer is not None and timer.duration_s > 0:
        parts.append(timer.time_elapsed(RunningStage.TRAINING) / timer.duration_s)
    if trainer.max_steps is not None and trainer.max_steps > 0:
        parts.append(trainer.global_step / trainer.max_steps)
    f = min(max(parts, default=0.0), 1.0)
    if trainer.world_size > 1:  # one stage change for all ranks: their clocks differ by milliseconds
        f = float(trainer.strategy.broadcast(f, src=0))
    return f


class MultiStepSchedule(torch.optim.lr_scheduler.MultiStepLR):
    """``MultiStepLR`` whose state is plain data (its ``milestones`` Counter is stored as a dict).

    A ``collections.Counter`` would make the checkpoint unloadable with ``torch.load(weights_only=True)``.
    """

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["milestones"] = {int(k): int(v) for k, v in state["milestones"].items()}
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state = dict(state_dict)
        state["milestones"] = Counter(state["milestones"])
        super().load_state_dict(state)


def _grad_scaler(module: Any) -> bool:
    """Whether the run scales its gradients (``16-mixed``): Lightning then unscales them itself before
    clipping, which a fused AdamW (unscaling inside its step) does not allow."""
    trainer = getattr(module, "_trainer", None)
    plugin = getattr(trainer, "precision_plugin", None)
    return getattr(plugin, "scaler", None) is not None


def clip_gradients(module: Any, optimizer: Any, clip_val: float | None, algorithm: Any) -> None:
    """``configure_gradient_clipping`` of the training modules: Lightning's own clipping, except for a fused
    AdamW, which Lightning's mixed-precision plugin refuses to clip (it reads "unscales internally" as "the
    gradients are scaled") even under ``bf16-mixed``, where nothing is scaled; fused is never used under a
    gradient scaler (:func:`optimizer_and_schedule`), so there the gradients are clipped as they are, with
    the same norm or value clipping."""
    if not getattr(optimizer, "defaults", {}).get("fused"):
        module.clip_gradients(optimizer, gradient_clip_val=clip_val, gradient_clip_algorithm=algorithm)
        return
    if not clip_val:
        return
    params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
    if str(getattr(algorithm, "value", algorithm) or "norm") == "value":
        torch.nn.utils.clip_grad_value_(params, clip_val)
    else:
        torch.nn.utils.clip_grad_norm_(params, clip_val)


def optimizer_and_schedule(module: Any, optim: OptimConfig, schedule: ScheduleConfig) -> dict[str, Any]:
    """``configure_optimizers``'s answer for a LightningModule: AdamW on its parameters (its fused kernel
    when ``optim.fused``, except under a gradient scaler) and the schedule
    (a :class:`FractionSchedule` stepped after every optimiser step when ``schedule.by_fraction``, with a
    ``lr schedule:`` line at each stage change; else :class:`MultiStepSchedule` on steps or epochs)."""
    optimizer = torch.optim.AdamW(module.parameters(), lr=optim.lr, weight_decay=optim.weight_decay,
                                  betas=tuple(optim.betas), fused=optim.fused and not _grad_scaler(module))
    if schedule.by_fraction:
        scheduler = FractionSchedule(optimizer, schedule, lambda: budget_fraction(module._trainer),
                                     lambda stage, f, lrs: log_stage(module._trainer, stage, f, lrs))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
    scheduler = MultiStepSchedule(optimizer, milestones=list(schedule.milestones), gamma=schedule.gamma)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": schedule.interval}}


def log_stage(trainer: Any, stage: str, fraction: float, lrs: list[float]) -> None:
    """One line in the console and ``train.log`` at each stage change of a :class:`FractionSchedule`."""
    if trainer is None or not trainer.is_global_zero:
        return
    timer = next((c for c in trainer.callbacks if isinstance(c, BudgetTimer)), None)
    clock = f", {timer.time_elapsed():.1f} s of {timer.duration_s:.0f} s" if timer is not None else ""
    rank_zero_info(f"lr schedule: {stage} at step {trainer.global_step}{clock} "
                   f"({100 * fraction:.1f}% of the budget): lr {lrs[0]:.4g}")


def log_initial_stage(module: Any) -> None:
    """``on_train_start``: the stage a run starts (or resumes) in, for a :class:`FractionSchedule`."""
    sched = module.lr_schedulers()
    if isinstance(sched, FractionSchedule):
        log_stage(module._trainer, str(sched.stage), budget_fraction(module._trainer), sched.get_last_lr())
