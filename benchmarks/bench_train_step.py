"""Training-step time of a config (default: the quick start) in the memory layouts and optimisers it
could use, interleaved so that a machine whose speed drifts favours none of them.

    .venv/bin/python benchmarks/bench_train_step.py [--data DIR] [--config FILE] [--rounds 4] [--steps 12]

``--data``: a native dataset (``handmvnet synth``); without it 64 samples of the quick start's rig are
rendered into a temp dir. Each case runs the same batches (forward, the config's losses, backward,
optimiser step) from the same initial weights; the figure is the median over rounds of the mean step
time, in ms. Cases: NCHW or channels_last (``trainer.channels_last``), AdamW with its default
(foreach) or its fused kernel.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from handmvnet.training.datamodule import HandDataModule  # noqa: E402
from handmvnet.training.losses import compute_losses  # noqa: E402
from handmvnet.training.module import HandMvNetModule  # noqa: E402
from handmvnet.training.run import prepare_run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _render(out: Path) -> Path:
    from handmvnet.synth.generate import SynthConfig, generate_dataset

    cfg = SynthConfig(rig="mvhand", image_size=(320, 240), seed=0)
    generate_dataset(cfg, out, 64, workers=1, progress=False)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "src/handmvnet/configs/quickstart_synth.yaml"))
    ap.add_argument("--data", default=None)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=12)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or str(_render(Path(tmp) / "synth"))
        spec = prepare_run(args.config, [f"data.root={data}", "trainer.channels_last=false"],
                           out=Path(tmp) / "runs")
        base = HandMvNetModule(spec.model_config, spec.cfg)
        dm = HandDataModule(spec.cfg.data, base.model.input_spec, seed=0)
        dm.setup("fit")
        it = iter(dm.train_dataloader())
        batches = [next(it) for _ in range(args.steps + 2)]
    cases = {}
    for layout in ("nchw", "channels_last"):
        for fused in (False, True):
            m = copy.deepcopy(base).train()
            if layout == "channels_last":
                m.model.to(memory_format=torch.channels_last)
            opt = torch.optim.AdamW(m.parameters(), lr=spec.cfg.optim.lr,
                                    weight_decay=spec.cfg.optim.weight_decay, fused=fused)
            cases[(layout, "fused" if fused else "foreach")] = (m, opt)

    clip = spec.cfg.trainer.gradient_clip_val

    def step(m: HandMvNetModule, opt: torch.optim.Optimizer, b: dict) -> None:
        out = m(b, b.get("fusion_mask"))
        loss = compute_losses(out, b, m.loss_cfg)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if clip:  # the config's clipping (Lightning's default: by norm)
            torch.nn.utils.clip_grad_norm_(m.parameters(), clip)
        opt.step()

    times: dict[tuple[str, str], list[float]] = {k: [] for k in cases}
    for m, opt in cases.values():  # warm-up: allocator, kernels
        for b in batches[:2]:
            step(m, opt, b)
    for _ in range(args.rounds):
        for key, (m, opt) in cases.items():
            t0 = time.perf_counter()
            for b in batches[2:]:
                step(m, opt, b)
            times[key].append((time.perf_counter() - t0) / args.steps * 1e3)
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               "unknown CPU")
    print(f"{Path(args.config).name}: batch {spec.cfg.data.batch_size}, {torch.get_num_threads()} threads, "
          f"{cpu}, torch {torch.__version__}")
    ref = statistics.median(times[("nchw", "foreach")])
    for (layout, opt_kind), ts in times.items():
        med = statistics.median(ts)
        print(f"  {layout:14s} AdamW {opt_kind:8s} {med:7.1f} ms/step  ({100 * (ref / med - 1):+5.1f} % "
              f"steps/s vs nchw foreach; rounds {', '.join(f'{t:.0f}' for t in ts)})")


if __name__ == "__main__":
    main()
