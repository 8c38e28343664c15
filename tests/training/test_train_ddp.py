"""Lightning's own DDP strategy with two CPU processes (gloo), launched by ``handmvnet train``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from _synthfix import TINY, make_synth

CONFIG = str(Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml")


@pytest.mark.timeout(240)
def test_two_process_cpu_ddp(tmp_path):
    synth = make_synth(tmp_path / "ds", samples=12)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PL_DISABLE_FORK": "1"}
    env.pop("HANDMVNET_RUN_DIR", None)
    cmd = [sys.executable, "-m", "handmvnet", "train", "--config", CONFIG, "--out", str(tmp_path / "runs"),
           "--set", *TINY, f"data.root={synth}", "trainer.devices=2", "trainer.strategy=ddp",
           "trainer.max_epochs=1", "data.limit_train_samples=4", "data.batch_size=1"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=230)
    assert res.returncode == 0, res.stderr[-3000:]
    runs = list((tmp_path / "runs").iterdir())
    assert len(runs) == 1, runs  # both ranks wrote into one run folder
    ck = torch.load(runs[0] / "checkpoints" / "last.ckpt", weights_only=True)
    # 4 samples over 2 ranks, 1 per batch: 2 optimiser steps, each on 2 samples (one per process)
    assert ck["global_step"] == 2
    assert "world_size=2" in res.stderr + res.stdout or "distributed_backend=gloo" in res.stderr + res.stdout
