"""Shared fixtures of the training tests: a tiny synthetic native dataset and config overrides."""

from __future__ import annotations

from pathlib import Path

TINY = [
    "trainer.accelerator=cpu", "trainer.devices=1", "trainer.max_epochs=2", "logging.progress_bar=false",
    "logging.tensorboard=false", "logging.picture_every_n_steps=0", "data.num_workers=0",
    "data.limit_val_samples=2",
]


def make_synth(root: Path, samples: int = 16, views: int = 3, seed: int = 0) -> Path:
    """A small native dataset rendered by the synthetic generator (random rig, 128×96 images)."""
    from handmvnet.synth.generate import SynthConfig, generate_dataset

    generate_dataset(SynthConfig(rig="random", num_views=views, image_size=(128, 96), seed=seed), root,
                     samples, split_fractions=(0.5, 0.25, 0.25), progress=False)
    return root
