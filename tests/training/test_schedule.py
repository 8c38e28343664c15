"""Schedules on the fraction of the budget: each stage at its stated fraction of a mocked clock, the
clock stops the run and continues on resume, step-count milestones still work, bad schedules refused."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch

from _synthfix import TINY, make_synth
from handmvnet.errors import ConfigError
from handmvnet.training.callbacks import StopAtStep
from handmvnet.training.config import ScheduleConfig, TrainerConfig, budget_seconds, check_schedule
from handmvnet.training.run import fit, prepare_run
from handmvnet.training.schedule import lr_factor, stage_of

CONFIG = str(Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml")


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return make_synth(tmp_path_factory.mktemp("sched") / "ds", samples=8)


def test_lr_factor_of_warmup_step_and_cosine():
    step = ScheduleConfig(milestones_frac=[0.74, 0.89], warmup_frac=0.02, gamma=0.3)
    cases = [(0.0, 0.01), (0.01, 0.505), (0.02, 1.0), (0.5, 1.0), (0.7399, 1.0), (0.74, 0.3), (0.88, 0.3),
             (0.89, 0.09), (1.0, 0.09), (1.5, 0.09)]
    for f, g in cases:
        assert math.isclose(lr_factor(f, step), g, rel_tol=1e-12), (f, g)
    assert [stage_of(f, step) for f in (0.0, 0.5, 0.8, 0.95)] == ["warm-up", "stage 1/3", "stage 2/3",
                                                                  "stage 3/3"]
    cos = ScheduleConfig(warmup_frac=0.2, kind="cosine")
    for f, g in [(0.1, 0.505), (0.2, 1.0), (0.6, 0.5), (1.0, 0.0)]:
        assert math.isclose(lr_factor(f, cos), g, rel_tol=1e-12, abs_tol=1e-15), (f, g)
    assert stage_of(0.1, cos) == "warm-up" and stage_of(0.3, cos) == "cosine"


class FakeClock:
    """A clock that moves only when told: one second at the start of every training batch."""

    def __init__(self, start: float = 0.0):
        self.now = start

    def __call__(self) -> float:
        return self.now


class TickAndRecord(pl.Callback):
    def __init__(self, clock: FakeClock):
        self.clock, self.lrs = clock, []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.clock.now += 1.0
        self.lrs.append(trainer.optimizers[0].param_groups[0]["lr"])


#: lr of optimiser steps 1..20 under a 20 s budget, 1 s per step, warm-up 0.1, milestones 0.5 / 0.75,
#: gamma 0.5, lr 1e-3: step n runs with the lr set after step n - 1, at fraction (n - 1) / 20
EXPECTED = [1e-5, 5.05e-4] + [1e-3] * 8 + [5e-4] * 5 + [2.5e-4] * 5


def _spec(synth: Path, out: Path, resume: Path | None = None):
    over = [*TINY, f"data.root={synth}", "data.limit_train_samples=4", "trainer.max_epochs=1000",
            "trainer.max_time=00:00:00:20", "schedule.milestones_frac=[0.5, 0.75]",
            "schedule.warmup_frac=0.1", "schedule.gamma=0.5", "data.val_split=null", "data.batch_size=1",
            "trainer.checkpoint_every_n_steps=4"]
    spec = prepare_run(CONFIG, over, out=out)
    spec.run_dir, spec.resume_from = out / "run", resume
    return spec


def test_stages_fire_at_their_fraction_of_a_mocked_clock(synth, tmp_path):
    clock = FakeClock()
    rec = TickAndRecord(clock)
    trainer = fit(_spec(synth, tmp_path), extra_callbacks=[rec], clock=clock)
    assert trainer.global_step == 20  # the mocked clock stopped the run at 20 s
    assert len(rec.lrs) == 20
    for n, (got, want) in enumerate(zip(rec.lrs, EXPECTED), 1):
        assert math.isclose(got, want, rel_tol=1e-9), (n, got, want)
    log = (tmp_path / "run" / "train.log").read_text()
    for line in ("lr schedule: warm-up at step 0, 0.0 s of 20 s (0.0% of the budget): lr 1e-05",
                 "lr schedule: stage 1/3 at step 2, 2.0 s of 20 s (10.0% of the budget): lr 0.001",
                 "lr schedule: stage 2/3 at step 10, 10.0 s of 20 s (50.0% of the budget): lr 0.0005",
                 "lr schedule: stage 3/3 at step 15, 15.0 s of 20 s (75.0% of the budget): lr 0.00025"):
        assert line in log, line
    with open(tmp_path / "run" / "logs" / "metrics.csv") as f:
        logged = [float(r["train/lr"]) for r in csv.DictReader(f) if r.get("train/lr")]
    assert len(logged) == 20 and all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(logged, EXPECTED))


def test_a_resumed_run_continues_the_clock_from_the_checkpoint(synth, tmp_path):
    clock = FakeClock()
    with pytest.raises(RuntimeError, match="on purpose"):
        fit(_spec(synth, tmp_path), extra_callbacks=[TickAndRecord(clock), StopAtStep(8)], clock=clock)
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    ck = torch.load(last, weights_only=True)
    assert ck["global_step"] == 8 and ck["callbacks"]["Timer"]["time_elapsed"]["train"] == 8.0
    # a new process's monotonic clock starts anywhere: only the elapsed time in the checkpoint counts
    later = FakeClock(start=5000.0)
    rec = TickAndRecord(later)
    trainer = fit(_spec(synth, tmp_path, resume=last), extra_callbacks=[rec], clock=later)
    assert trainer.global_step == 20
    assert len(rec.lrs) == 12
    for n, (got, want) in enumerate(zip(rec.lrs, EXPECTED[8:]), 9):
        assert math.isclose(got, want, rel_tol=1e-9), (n, got, want)
    log = (tmp_path / "run" / "train.log").read_text().split("resumed from")[1]
    assert "lr schedule: stage 1/3 at step 8, 8.0 s of 20 s (40.0% of the budget): lr 0.001" in log
    assert "stage 2/3 at step 10, 10.0 s" in log and "warm-up" not in log


@pytest.mark.parametrize("schedule", [
    ["schedule.milestones=[2]", "schedule.interval=step"],                 # step counts (unchanged)
    ["schedule.milestones_frac=[0.5]", "trainer.max_steps=4"],             # a fraction of max_steps
])  # fmt: skip
def test_step_budgets(synth, tmp_path, schedule):
    over = [*TINY, f"data.root={synth}", "data.limit_train_samples=4", "trainer.max_epochs=2",
            "schedule.gamma=0.5", "data.val_split=null", *schedule]
    spec = prepare_run(CONFIG, over, out=tmp_path)
    fit(spec)
    with open(spec.run_dir / "logs" / "metrics.csv") as f:
        logged = [float(r["train/lr"]) for r in csv.DictReader(f) if r.get("train/lr")]
    assert logged == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4], rel=1e-6)


@pytest.mark.parametrize("schedule, trainer, words", [
    ({"milestones_frac": [0.5]}, {}, "set 'trainer.max_time' or 'trainer.max_steps'"),
    ({"kind": "cosine"}, {"max_time": None}, "set 'trainer.max_time'"),
    ({"milestones_frac": [0.8, 0.7]}, {"max_time": "00:00:15:00"}, "must increase strictly"),
    ({"milestones_frac": [0.5, 1.0]}, {"max_time": "00:00:15:00"}, "inside (0, 1)"),
    ({"milestones_frac": [0.5], "kind": "cosine"}, {"max_steps": 10}, "no use with 'kind: cosine'"),
    ({"milestones_frac": [0.1], "warmup_frac": 0.2}, {"max_steps": 10}, "ends before the first milestone"),
    ({"warmup_frac": 0.01}, {"max_time": "15 minutes"}, "DD:HH:MM:SS"),
])  # fmt: skip
def test_bad_schedules_are_one_line(schedule, trainer, words):
    with pytest.raises(ConfigError) as e:
        check_schedule(ScheduleConfig(**schedule), TrainerConfig(**trainer), "c.yaml")
    assert words in str(e.value) and "\n" not in str(e.value) and str(e.value).startswith("c.yaml: ")


def test_budget_seconds():
    assert budget_seconds("00:00:15:00") == 900.0 and budget_seconds("01:02:03:04") == 93784.0
    assert budget_seconds(None) is None


def test_quickstart_config_schedules_by_fractions_with_view_dropout(tmp_path):
    from handmvnet.training.config import load_train_config

    qs = Path(CONFIG).with_name("quickstart_synth.yaml")
    cfg = load_train_config(qs, [f"data.root={tmp_path}"])
    assert cfg.schedule.by_fraction and cfg.schedule.milestones_frac == [0.74, 0.89]
    assert cfg.schedule.warmup_frac == 0.02 and cfg.trainer.max_time == "00:00:15:00"
    vd = cfg.data.view_dropout
    assert vd.enabled and vd.min_views == 2 and 0 < vd.prob < 1
    # the full rig for the last learning-rate stage
    assert vd.supervise_dropped and vd.until_frac == cfg.schedule.milestones_frac[-1]
