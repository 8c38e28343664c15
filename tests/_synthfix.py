"""Shared fixtures of the training, evaluation and inference tests: a tiny native dataset, overrides."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

TINY = [
    "trainer.accelerator=cpu", "trainer.devices=1", "trainer.max_epochs=2", "logging.progress_bar=false",
    "logging.tensorboard=false", "logging.picture_every_n_steps=0", "data.num_workers=0",
    "data.limit_val_samples=2",
]


def make_synth(root: Path, samples: int = 16, views: int = 3, seed: int = 0, rig: str = "random",
               size: str = "128x96", fractions: str = "0.5,0.25,0.25") -> Path:
    """A small native dataset rendered by ``handmvnet synth`` (a separate process: the renderer's EGL
    context must not share a process with later imports, see the report)."""
    cmd = [sys.executable, "-m", "handmvnet", "synth", "--out", str(root), "--rig", rig,
           "--views", str(views), "--image-size", size, "--samples", str(samples), "--seed", str(seed),
           "--split-fractions", fractions, "--quiet"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return root
